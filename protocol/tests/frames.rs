//! Byte-exact frame layouts, the frame clock and the group order.
#![allow(clippy::unwrap_used)]

mod common;

use mambatalk_protocol::frames::FRAME_HEADER_LEN;
use mambatalk_protocol::rotation::{axis_angle_to_matrix, axis_angle_to_quaternion};
use mambatalk_protocol::{
    ChannelGroup, ChannelSet, FrameBatch, FrameLayout, MotionFrame, RotationFormat, frame_count,
    time_code,
};

#[test]
fn binary_layout_is_byte_exact() {
    let layout = FrameLayout::new(
        ChannelSet::NONE
            .with(ChannelGroup::Trans, true)
            .with(ChannelGroup::Contacts, true),
        RotationFormat::Rot6d,
    );
    let b = FrameBatch::from_clock(
        7,
        layout,
        16_000,
        vec![
            1.0, 2.0, 3.0, 0.0, 0.5, 1.0, 0.25, //
            -1.0, -2.0, -3.0, 1.0, 1.0, 0.0, 0.0,
        ],
    )
    .unwrap();
    assert_eq!(b.time_codes(), &[3733, 4266]);

    let mut expected = Vec::new();
    expected.extend_from_slice(b"MTF1");
    expected.extend_from_slice(&[1, 0]); // version
    expected.extend_from_slice(&[0x18, 0x02]); // flags: trans | contacts, rot6d (2 << 8)
    expected.extend_from_slice(&[7, 0, 0, 0, 0, 0, 0, 0]); // first
    expected.extend_from_slice(&[2, 0, 0, 0]); // count
    expected.extend_from_slice(&[7, 0, 0, 0]); // floats per frame
    expected.extend_from_slice(&3733u64.to_le_bytes());
    expected.extend_from_slice(&4266u64.to_le_bytes());
    for v in b.values() {
        expected.extend_from_slice(&v.to_le_bytes());
    }
    assert_eq!(expected.len(), FRAME_HEADER_LEN + 2 * 8 + 2 * 7 * 4);
    assert_eq!(b.to_binary(), expected);
    // 1.0f32 little-endian at the first value.
    assert_eq!(&expected[40..44], &[0x00, 0x00, 0x80, 0x3f]);
}

#[test]
fn flags_encode_groups_and_rotation() {
    assert_eq!(
        FrameLayout::new(ChannelSet::ALL, RotationFormat::AxisAngle).flags(),
        0x007f
    );
    assert_eq!(
        FrameLayout::new(ChannelSet::default(), RotationFormat::Quaternion).flags(),
        0x010f
    );
    assert_eq!(
        FrameLayout::new(ChannelSet::default(), RotationFormat::Matrix).flags(),
        0x030f
    );
    for rotation in RotationFormat::ALL {
        for bits in 1u16..128 {
            let layout = FrameLayout::new(ChannelSet::from_bits(bits), rotation);
            assert_eq!(FrameLayout::from_flags(layout.flags()).unwrap(), layout);
        }
    }
}

#[test]
fn floats_per_frame_follow_the_table() {
    let sizes = |r: RotationFormat| ChannelGroup::ALL.map(|g| g.len(r));
    assert_eq!(
        sizes(RotationFormat::AxisAngle),
        [75, 90, 100, 3, 4, 165, 228]
    );
    assert_eq!(
        sizes(RotationFormat::Quaternion),
        [100, 120, 100, 3, 4, 165, 228]
    );
    assert_eq!(
        sizes(RotationFormat::Rot6d),
        [150, 180, 100, 3, 4, 165, 228]
    );
    assert_eq!(
        sizes(RotationFormat::Matrix),
        [225, 270, 100, 3, 4, 165, 228]
    );
    assert_eq!(
        FrameLayout::new(ChannelSet::ALL, RotationFormat::Matrix).floats_per_frame(),
        995
    );
    assert_eq!(
        FrameLayout::new(
            ChannelSet::ALL.with(ChannelGroup::Vrm, false),
            RotationFormat::Matrix
        )
        .floats_per_frame(),
        767
    );
}

#[test]
fn group_ranges_are_in_canonical_order() {
    let layout = FrameLayout::new(ChannelSet::ALL, RotationFormat::Quaternion);
    assert_eq!(layout.range(ChannelGroup::Body), Some(0..100));
    assert_eq!(layout.range(ChannelGroup::Hands), Some(100..220));
    assert_eq!(layout.range(ChannelGroup::Face), Some(220..320));
    assert_eq!(layout.range(ChannelGroup::Trans), Some(320..323));
    assert_eq!(layout.range(ChannelGroup::Contacts), Some(323..327));
    assert_eq!(layout.range(ChannelGroup::JointPositions), Some(327..492));
    assert_eq!(layout.range(ChannelGroup::Vrm), Some(492..720));
    let sparse = FrameLayout::new(
        ChannelSet::NONE.with(ChannelGroup::Face, true),
        RotationFormat::Matrix,
    );
    assert_eq!(sparse.range(ChannelGroup::Face), Some(0..100));
    assert_eq!(sparse.range(ChannelGroup::Body), None);
}

#[test]
fn encode_frame_places_each_joint() {
    let mut f = MotionFrame::default();
    f.pose[0] = [0.1, 0.2, 0.3];
    f.pose[22] = [0.4, 0.0, 0.0]; // jaw, inside `body`
    f.pose[25] = [0.0, 0.5, 0.0]; // first left-hand joint, first of `hands`
    f.expression[99] = 1.5;
    f.trans = [0.0, 1.0, 2.0];
    f.contacts = [1.0, 0.0, 0.5, 0.25];
    f.joint_positions[54] = [9.0, 8.0, 7.0];

    let layout = FrameLayout::new(ChannelSet::ALL, RotationFormat::Quaternion);
    let b = FrameBatch::from_motion(0, layout, 16_000, &[f.clone()]).unwrap();
    let body = b.group(0, ChannelGroup::Body).unwrap();
    assert_eq!(&body[0..4], &axis_angle_to_quaternion([0.1, 0.2, 0.3]));
    assert_eq!(
        &body[22 * 4..23 * 4],
        &axis_angle_to_quaternion([0.4, 0.0, 0.0])
    );
    assert_eq!(&body[4..8], &[1.0, 0.0, 0.0, 0.0]);
    let hands = b.group(0, ChannelGroup::Hands).unwrap();
    assert_eq!(&hands[0..4], &axis_angle_to_quaternion([0.0, 0.5, 0.0]));
    assert_eq!(b.group(0, ChannelGroup::Face).unwrap()[99], 1.5);
    assert_eq!(b.group(0, ChannelGroup::Trans).unwrap(), &[0.0, 1.0, 2.0]);
    assert_eq!(
        b.group(0, ChannelGroup::Contacts).unwrap(),
        &[1.0, 0.0, 0.5, 0.25]
    );
    assert_eq!(
        &b.group(0, ChannelGroup::JointPositions).unwrap()[162..165],
        &[9.0, 8.0, 7.0]
    );

    let m = FrameLayout::new(
        ChannelSet::NONE.with(ChannelGroup::Body, true),
        RotationFormat::Matrix,
    );
    let b = FrameBatch::from_motion(0, m, 16_000, &[f]).unwrap();
    assert_eq!(
        &b.frame(0).unwrap()[..9],
        &axis_angle_to_matrix([0.1, 0.2, 0.3])
    );
    assert_eq!(b.frame(1), None);
}

#[test]
fn from_clock_uses_the_time_code_rule() {
    let layout = FrameLayout::new(
        ChannelSet::NONE.with(ChannelGroup::Trans, true),
        RotationFormat::AxisAngle,
    );
    for rate in [8000u32, 11_025, 16_000, 22_050, 44_100, 48_000] {
        let b = FrameBatch::from_clock(100, layout, rate, vec![0.0; 3 * 5]).unwrap();
        let expected: Vec<u64> = (100..105).map(|i| i * u64::from(rate) / 30).collect();
        assert_eq!(b.time_codes(), expected.as_slice());
        assert_eq!(b.indices(), 100..105);
    }
}

#[test]
fn end_of_stream_frame_count_examples() {
    // 1 s at 16 kHz → 30 frames; one more sample → 31.
    assert_eq!(frame_count(16_000, 16_000), 30);
    assert_eq!(frame_count(16_001, 16_000), 31);
    // 0.5 s at 44.1 kHz → 15 frames.
    assert_eq!(frame_count(22_050, 44_100), 15);
    // 100 samples at 8 kHz (12.5 ms) → 1 frame; nothing → 0 frames.
    assert_eq!(frame_count(100, 8_000), 1);
    assert_eq!(frame_count(0, 8_000), 0);
    // The last frame's time code is below the sample count.
    assert!(time_code(frame_count(16_001, 16_000) - 1, 16_000) < 16_001);
}

#[test]
fn json_values_survive_exactly() {
    // Many varied f32 values, including tiny and large magnitudes.
    let mut rng = common::Rng(12345);
    let layout = FrameLayout::new(
        ChannelSet::NONE.with(ChannelGroup::Face, true),
        RotationFormat::AxisAngle,
    );
    let values: Vec<f32> = (0..100 * 50)
        .map(|i| {
            let v = rng.next_f32();
            match i % 4 {
                0 => v,
                1 => v * 1e-30,
                2 => v * 1e30,
                _ => v / 3.0,
            }
        })
        .collect();
    let b = FrameBatch::from_clock(0, layout, 16_000, values).unwrap();
    assert_eq!(FrameBatch::from_json(&b.to_json()).unwrap(), b);
}
