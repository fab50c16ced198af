//! [`MotionState`]: decoded part vectors to output frames (axis-angle assembly, translation
//! integration, smoothing, intensity and interrupt blending), shared by the session and the
//! offline reference.

use super::*;

/// One frame's decoded part vectors.
pub(super) struct Decoded<'a> {
    pub(super) upper: &'a [f32],
    pub(super) hands: &'a [f32],
    pub(super) lower: &'a [f32],
    pub(super) face: &'a [f32],
    pub(super) global: &'a [f32],
}

impl<'a> Decoded<'a> {
    /// Row `r` of the decoded vectors of many frames, each `[rows * width]` with the part's
    /// VQ width ([`crate::skeleton::Part::vq_dims`]; the global motion has the lower body's).
    pub(super) fn row(all: [&'a [f32]; 5], r: usize) -> Self {
        use crate::skeleton::Part;
        let [face, upper, hands, lower, global] = all;
        let at = |v: &'a [f32], part: Part| {
            let w = part.vq_dims();
            &v[r * w..(r + 1) * w]
        };
        Decoded {
            upper: at(upper, Part::Upper),
            hands: at(hands, Part::Hands),
            lower: at(lower, Part::Lower),
            face: at(face, Part::Face),
            global: at(global, Part::Lower),
        }
    }
}

/// Turns decoded parts into output frames: axis-angle assembly, translation integration,
/// intensity and interrupt blending. Shared by the session and the offline reference.
#[derive(Clone, Debug)]
pub(super) struct MotionState {
    pub(super) integrator: Integrator,
    pub(super) interrupt: Option<Interrupt>,
    /// [`crate::generator::StreamOptions::smoothing`] and its state: the low-passed upper,
    /// hands, leg 6D and face vectors (empty before the first frame).
    pub(super) smoothing: f32,
    pub(super) smoothed: Vec<f32>,
}

impl MotionState {
    pub(super) fn new(init: [f32; 3], smoothing: f32) -> Self {
        Self {
            integrator: Integrator::new(init),
            interrupt: None,
            smoothing,
            smoothed: Vec::new(),
        }
    }

    /// Low-passes `p`'s rotation and face vectors into `self.smoothed` (upper, hands, leg 6D,
    /// face; a plain copy when smoothing is off or on the first frame).
    pub(super) fn smooth(&mut self, p: &Decoded) {
        let x = p
            .upper
            .iter()
            .chain(p.hands)
            .chain(&p.lower[..54])
            .chain(p.face);
        let a = self.smoothing;
        if a > 0.0 && !self.smoothed.is_empty() {
            for (s, v) in self.smoothed.iter_mut().zip(x) {
                *s = a * *s + (1.0 - a) * v;
            }
        } else {
            self.smoothed.clear();
            self.smoothed.extend(x);
        }
    }

    pub(super) fn frame(&mut self, index: u64, raw: &Decoded, intensity: f32) -> Frame {
        self.smooth(raw);
        let (upper, rest) = self.smoothed.split_at(78);
        let (hands, rest) = rest.split_at(180);
        let (legs, face) = rest.split_at(54);
        let mut poses = [0f32; POSE_AA_DIMS];
        for (joints, six6) in [
            (&UPPER_JOINTS[..], upper),
            (&HAND_JOINTS[..], hands),
            (&LOWER_JOINTS[..], legs),
        ] {
            let aa: Vec<f32> = six6
                .chunks_exact(6)
                .flat_map(|d| rot::rot6d_to_axis_angle_stable(six(d)))
                .collect();
            scatter_joints(&mut poses, joints, 3, &aa);
        }
        poses[3 * JAW..3 * JAW + 3]
            .copy_from_slice(&rot::rot6d_to_axis_angle_stable(six(&face[0..6])));
        let mut expressions = face[6..6 + NUM_EXPRESSIONS].to_vec();
        // Contacts are probabilities: the regressed values are clamped to 0..=1.
        let contacts = [raw.lower[57], raw.lower[58], raw.lower[59], raw.lower[60]]
            .map(|c| if c.is_nan() { c } else { c.clamp(0.0, 1.0) });
        // Translation: forward Euler with the previous frame's velocity (x, z), height as is.
        let trans = self.integrator.next(raw.global);
        // Intensity and interrupt blending scale rotations (towards identity along the
        // geodesic: axis-angle scaled) and expressions.
        let scale = intensity * (1.0 - self.interrupt_weight(index));
        if scale != 1.0 {
            for v in poses[3..].iter_mut() {
                *v *= scale;
            }
            for v in expressions.iter_mut() {
                *v *= scale;
            }
        }
        Frame {
            index,
            time_code: frame_centre(index),
            poses,
            expressions,
            trans,
            contacts,
        }
    }

    /// Rest weight of frame `index` (0 = live motion, 1 = rest), advancing the interrupt.
    pub(super) fn interrupt_weight(&mut self, index: u64) -> f32 {
        let Some(int) = &mut self.interrupt else {
            return 0.0;
        };
        let ramp = INTERRUPT_FRAMES as f32;
        if !int.returning {
            int.step += 1;
            let w = (int.step as f32 / ramp).min(1.0);
            if int.step >= INTERRUPT_FRAMES && index + 1 >= int.resume_at {
                int.returning = true;
                int.step = 0;
            }
            w
        } else {
            int.step += 1;
            let w = 1.0 - (int.step as f32 / ramp).min(1.0);
            if int.step >= INTERRUPT_FRAMES {
                self.interrupt = None;
            }
            w
        }
    }
}

/// Mutable references to one part of the state of the sessions `idx` (ascending), in order.
pub(super) fn select<'a, 'm: 'a, T: 'a>(
    sessions: &'a mut [&mut StreamSession<'m>],
    idx: &[usize],
    part: impl Fn(&'a mut StreamSession<'m>) -> &'a mut T,
) -> Vec<&'a mut T> {
    sessions
        .iter_mut()
        .enumerate()
        .filter(|(i, _)| idx.contains(i))
        .map(|(_, s)| part(s))
        .collect()
}
