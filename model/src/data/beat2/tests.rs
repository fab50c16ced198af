#![allow(clippy::unwrap_used)]

use super::*;

#[test]
fn speaker_mapping() {
    assert_eq!(speaker_id(2), Some(1));
    assert_eq!(speaker_id(30), Some(7));
    assert_eq!(speaker_id(28), Some(13));
    assert_eq!(speaker_id(27), Some(18));
    assert_eq!(speaker_id(25), Some(24));
    assert_eq!(speaker_id(0), None);
    assert_eq!(speaker_id(26), None);
    assert_eq!(speaker_number("2_scott_0_1_1").unwrap(), 2);
    assert!(matches!(
        speaker_number("scott_2"),
        Err(DataError::BadId { .. })
    ));
}

#[test]
fn mirror_map_is_an_involution_that_swaps_sides() {
    let map = mirror_joints();
    for j in 0..NUM_JOINTS {
        assert_eq!(map[map[j]], j);
    }
    assert_eq!(map[1], 2);
    assert_eq!(map[23], 24);
    assert_eq!(map[25], 40);
    assert_eq!(map[0], 0);
    assert_eq!(map[22], 22);
}
