//! Joint rotation encodings and the conversions from axis-angle.
//!
//! The model produces SMPL-X poses as axis-angle vectors (the rotation axis scaled by
//! the angle in radians). A client picks one of four wire encodings with
//! `start.rotation`:
//!
//! | format       | floats | content                                                       |
//! |--------------|--------|---------------------------------------------------------------|
//! | `axis_angle` | 3      | `x, y, z` (radians × unit axis)                               |
//! | `quaternion` | 4      | `w, x, y, z` (unit, `w ≥ 0`; order [`QUATERNION_ORDER`])       |
//! | `rot6d`      | 6      | first two **rows** of `R`: `R00 R01 R02 R10 R11 R12`           |
//! | `matrix`     | 9      | `R` row-major: `R00 R01 R02 R10 … R22`                         |
//!
//! `R` is the rotation matrix acting on column vectors (`v' = R v`), the convention of
//! SMPL-X (Rodrigues' formula). All conversions are computed in `f64` and rounded to
//! `f32` once.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Component order of quaternions on the wire, echoed as `ready.quaternion_order`.
pub const QUATERNION_ORDER: &str = "wxyz";

/// Angles below this (radians) use Taylor expansions instead of `sin θ / θ` etc.
const SMALL_ANGLE: f64 = 1e-6;

/// Encoding of every joint rotation in a frame (`start.rotation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationFormat {
    /// Axis-angle, 3 floats.
    #[default]
    AxisAngle,
    /// Unit quaternion `w, x, y, z`, 4 floats.
    Quaternion,
    /// First two rows of the rotation matrix, 6 floats.
    Rot6d,
    /// Full row-major rotation matrix, 9 floats.
    Matrix,
}

impl RotationFormat {
    /// Every format, in code order.
    pub const ALL: [RotationFormat; 4] = [
        RotationFormat::AxisAngle,
        RotationFormat::Quaternion,
        RotationFormat::Rot6d,
        RotationFormat::Matrix,
    ];

    /// Floats per joint.
    pub const fn components(self) -> usize {
        match self {
            RotationFormat::AxisAngle => 3,
            RotationFormat::Quaternion => 4,
            RotationFormat::Rot6d => 6,
            RotationFormat::Matrix => 9,
        }
    }

    /// The wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            RotationFormat::AxisAngle => "axis_angle",
            RotationFormat::Quaternion => "quaternion",
            RotationFormat::Rot6d => "rot6d",
            RotationFormat::Matrix => "matrix",
        }
    }

    /// The 2-bit code stored in bits 8–9 of the binary frame flags.
    pub const fn code(self) -> u16 {
        match self {
            RotationFormat::AxisAngle => 0,
            RotationFormat::Quaternion => 1,
            RotationFormat::Rot6d => 2,
            RotationFormat::Matrix => 3,
        }
    }

    /// The format with this 2-bit code.
    pub const fn from_code(code: u16) -> Option<Self> {
        match code {
            0 => Some(RotationFormat::AxisAngle),
            1 => Some(RotationFormat::Quaternion),
            2 => Some(RotationFormat::Rot6d),
            3 => Some(RotationFormat::Matrix),
            _ => None,
        }
    }

    /// Appends the encoding of one axis-angle rotation to `out`.
    pub fn encode_into(self, axis_angle: [f32; 3], out: &mut Vec<f32>) {
        match self {
            RotationFormat::AxisAngle => out.extend_from_slice(&axis_angle),
            RotationFormat::Quaternion => {
                out.extend_from_slice(&axis_angle_to_quaternion(axis_angle))
            }
            RotationFormat::Rot6d => out.extend_from_slice(&axis_angle_to_rot6d(axis_angle)),
            RotationFormat::Matrix => out.extend_from_slice(&axis_angle_to_matrix(axis_angle)),
        }
    }
}

impl fmt::Display for RotationFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error returned when parsing an unknown [`RotationFormat`] name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown rotation format {0:?} (expected axis_angle, quaternion, rot6d or matrix)")]
pub struct UnknownRotationFormat(pub String);

impl FromStr for RotationFormat {
    type Err = UnknownRotationFormat;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        RotationFormat::ALL
            .into_iter()
            .find(|f| f.as_str() == s)
            .ok_or_else(|| UnknownRotationFormat(s.to_owned()))
    }
}

fn to_f64(v: [f32; 3]) -> [f64; 3] {
    [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])]
}

/// Converts axis-angle to a unit quaternion `[w, x, y, z]` with `w ≥ 0`.
///
/// `w = cos(θ/2)`, `(x, y, z) = axis · sin(θ/2)` where `θ = |aa|`. Angles above π
/// (`w < 0`) are returned negated, which is the same rotation.
pub fn axis_angle_to_quaternion(axis_angle: [f32; 3]) -> [f32; 4] {
    let [x, y, z] = to_f64(axis_angle);
    let theta2 = x * x + y * y + z * z;
    let theta = theta2.sqrt();
    let (w, k) = if theta < SMALL_ANGLE {
        // sin(θ/2)/θ ≈ 1/2 − θ²/48
        (1.0 - theta2 / 8.0, 0.5 - theta2 / 48.0)
    } else {
        let half = theta / 2.0;
        (half.cos(), half.sin() / theta)
    };
    let sign = if w < 0.0 { -1.0 } else { 1.0 };
    [
        (sign * w) as f32,
        (sign * k * x) as f32,
        (sign * k * y) as f32,
        (sign * k * z) as f32,
    ]
}

/// Converts axis-angle to a row-major 3×3 rotation matrix (Rodrigues' formula), computed
/// and returned in f64 (the BVH export's Euler decomposition needs the extra digits).
///
/// `R = I + (sin θ / θ) K + ((1 − cos θ) / θ²) K²`, with `K` the cross-product matrix
/// of the axis-angle vector. Rows are `m[0]`, `m[1]`, `m[2]`.
pub fn axis_angle_to_matrix_f64(axis_angle: [f32; 3]) -> [[f64; 3]; 3] {
    let [x, y, z] = to_f64(axis_angle);
    let theta2 = x * x + y * y + z * z;
    let (a, b) = if theta2.sqrt() < SMALL_ANGLE {
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        let theta = theta2.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    [
        [
            1.0 - b * (y * y + z * z),
            b * x * y - a * z,
            b * x * z + a * y,
        ],
        [
            b * x * y + a * z,
            1.0 - b * (x * x + z * z),
            b * y * z - a * x,
        ],
        [
            b * x * z - a * y,
            b * y * z + a * x,
            1.0 - b * (x * x + y * y),
        ],
    ]
}

/// Converts axis-angle to a row-major 3×3 rotation matrix, flattened:
/// [`axis_angle_to_matrix_f64`] rounded to f32.
pub fn axis_angle_to_matrix(axis_angle: [f32; 3]) -> [f32; 9] {
    let [r0, r1, r2] = axis_angle_to_matrix_f64(axis_angle);
    [
        r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2],
    ]
    .map(|v| v as f32)
}

/// Converts axis-angle to the 6D representation: the first two rows of the matrix.
pub fn axis_angle_to_rot6d(axis_angle: [f32; 3]) -> [f32; 6] {
    matrix_to_rot6d(&axis_angle_to_matrix(axis_angle))
}

/// The first two rows of a row-major matrix: `R00 R01 R02 R10 R11 R12`.
pub fn matrix_to_rot6d(matrix: &[f32; 9]) -> [f32; 6] {
    [
        matrix[0], matrix[1], matrix[2], matrix[3], matrix[4], matrix[5],
    ]
}

/// Rebuilds a row-major rotation matrix from the 6D representation (Gram–Schmidt).
///
/// `r0 = normalise(a)`, `r1 = normalise(b − (r0·b) r0)`, `r2 = r0 × r1`, where `a` and
/// `b` are the two transmitted rows. Degenerate input (zero or parallel rows, NaN)
/// yields the identity.
pub fn rot6d_to_matrix(rot6d: [f32; 6]) -> [f32; 9] {
    let a = to_f64([rot6d[0], rot6d[1], rot6d[2]]);
    let b = to_f64([rot6d[3], rot6d[4], rot6d[5]]);
    let dot = |u: [f64; 3], v: [f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let norm_a = dot(a, a).sqrt();
    if norm_a.is_nan() || norm_a <= 1e-12 {
        return IDENTITY;
    }
    let r0 = a.map(|v| v / norm_a);
    let p = dot(r0, b);
    let c = [b[0] - p * r0[0], b[1] - p * r0[1], b[2] - p * r0[2]];
    let norm_c = dot(c, c).sqrt();
    if norm_c.is_nan() || norm_c <= 1e-12 {
        return IDENTITY;
    }
    let r1 = c.map(|v| v / norm_c);
    let r2 = [
        r0[1] * r1[2] - r0[2] * r1[1],
        r0[2] * r1[0] - r0[0] * r1[2],
        r0[0] * r1[1] - r0[1] * r1[0],
    ];
    [
        r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2],
    ]
    .map(|v| v as f32)
}

/// Converts a quaternion `[w, x, y, z]` (normalised first) to a row-major matrix.
/// A zero or non-finite quaternion yields the identity.
pub fn quaternion_to_matrix(q: [f32; 4]) -> [f32; 9] {
    let [w, x, y, z] = q.map(f64::from);
    let n = (w * w + x * x + y * y + z * z).sqrt();
    if !n.is_finite() || n <= 1e-12 {
        return IDENTITY;
    }
    let (w, x, y, z) = (w / n, x / n, y / n, z / n);
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]
    .map(|v| v as f32)
}

/// The row-major identity matrix.
pub const IDENTITY: [f32; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn zero_rotation_is_identity_everywhere() {
        assert_eq!(axis_angle_to_quaternion([0.0; 3]), [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(axis_angle_to_matrix([0.0; 3]), IDENTITY);
        assert_eq!(
            axis_angle_to_rot6d([0.0; 3]),
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
    }

    #[test]
    fn quarter_turn_about_z() {
        let half_pi = std::f32::consts::FRAC_PI_2;
        let m = axis_angle_to_matrix([0.0, 0.0, half_pi]);
        // x axis goes to y axis: column 0 is (0, 1, 0).
        assert!(close(
            &m,
            &[0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            1e-6
        ));
        let q = axis_angle_to_quaternion([0.0, 0.0, half_pi]);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert!(close(&q, &[s, 0.0, 0.0, s], 1e-6));
    }

    #[test]
    fn conversions_agree() {
        for aa in [
            [0.3f32, -0.2, 0.9],
            [2.5, 1.0, -0.4],
            [1e-8, 0.0, -2e-8],
            [-3.0, 0.1, 0.2],
        ] {
            let m = axis_angle_to_matrix(aa);
            assert!(close(
                &quaternion_to_matrix(axis_angle_to_quaternion(aa)),
                &m,
                1e-5
            ));
            assert!(close(&rot6d_to_matrix(axis_angle_to_rot6d(aa)), &m, 1e-5));
            let q = axis_angle_to_quaternion(aa);
            assert!(q[0] >= 0.0);
            let n: f32 = q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn degenerate_rot6d_is_identity() {
        assert_eq!(rot6d_to_matrix([0.0; 6]), IDENTITY);
        assert_eq!(rot6d_to_matrix([1.0, 0.0, 0.0, 2.0, 0.0, 0.0]), IDENTITY);
        assert_eq!(rot6d_to_matrix([f32::NAN; 6]), IDENTITY);
    }
}
