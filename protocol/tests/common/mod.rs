//! Helpers shared by the integration tests.
#![allow(dead_code, clippy::unwrap_used)]

use mambatalk_protocol::{FrameBatch, FrameLayout, MotionFrame, NUM_EXPRESSIONS, NUM_JOINTS};

/// A tiny deterministic pseudo-random generator (xorshift), values in `[-1, 1)`.
pub(crate) struct Rng(pub u64);

impl Rng {
    pub(crate) fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// A motion frame with varied content.
pub(crate) fn motion_frame(rng: &mut Rng) -> MotionFrame {
    let mut f = MotionFrame::default();
    for j in 0..NUM_JOINTS {
        f.pose[j] = [rng.next_f32(), rng.next_f32(), rng.next_f32()];
        f.joint_positions[j] = [rng.next_f32(), rng.next_f32() + 1.0, rng.next_f32()];
    }
    for e in 0..NUM_EXPRESSIONS {
        f.expression[e] = rng.next_f32() * 3.0;
    }
    f.trans = [rng.next_f32(), 0.9, rng.next_f32()];
    f.contacts = [0.0, 1.0, 0.25, 0.75];
    f
}

/// A batch of `count` varied frames starting at `first`, at 16 kHz.
pub(crate) fn batch(layout: FrameLayout, first: u64, count: usize) -> FrameBatch {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ first);
    let frames: Vec<MotionFrame> = (0..count).map(|_| motion_frame(&mut rng)).collect();
    FrameBatch::from_motion(first, layout, 16_000, &frames).unwrap()
}
