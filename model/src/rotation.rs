//! Rotation conversions with the conventions of MambaTalk's `utils/rotation_conversions.py`
//! (a pytorch3d copy): quaternions are `(w, x, y, z)`, rotation 6D is the first two ROWS of
//! the matrix (`[R00, R01, R02, R10, R11, R12]`), matrix -> quaternion is the old copysign
//! variant. Every function computes in f32, the precision of the reference.
//!
//! Scalar functions act on one rotation; the `*_t` functions map them over a tensor whose
//! last dimension(s) hold rotations (`[..., 3]`, `[..., 4]`, `[..., 6]` or `[..., 3, 3]`).
//! [`rot6d_to_matrix_diff`] is a differentiable tensor version for training losses.

use candle_core::{D, Result, Tensor};

/// A rotation matrix, row-major.
pub type Mat3 = [[f32; 3]; 3];

/// Below this angle `sin(θ/2)/θ` is replaced by its series `1/2 - θ²/48`.
const SMALL_ANGLE: f32 = 1e-6;

fn sin_half_over_angle(angle: f32) -> f32 {
    if angle.abs() < SMALL_ANGLE {
        0.5 - angle * angle / 48.0
    } else {
        (angle * 0.5).sin() / angle
    }
}

/// Axis-angle `[3]` (radians, axis scaled by angle) -> quaternion `(w, x, y, z)`.
pub fn axis_angle_to_quaternion(aa: [f32; 3]) -> [f32; 4] {
    let angle = (aa[0] * aa[0] + aa[1] * aa[1] + aa[2] * aa[2]).sqrt();
    let s = sin_half_over_angle(angle);
    [(angle * 0.5).cos(), aa[0] * s, aa[1] * s, aa[2] * s]
}

/// Quaternion `(w, x, y, z)` (any norm) -> rotation matrix.
pub fn quaternion_to_matrix(q: [f32; 4]) -> Mat3 {
    let [r, i, j, k] = q;
    let two_s = 2.0 / (r * r + i * i + j * j + k * k);
    [
        [
            1.0 - two_s * (j * j + k * k),
            two_s * (i * j - k * r),
            two_s * (i * k + j * r),
        ],
        [
            two_s * (i * j + k * r),
            1.0 - two_s * (i * i + k * k),
            two_s * (j * k - i * r),
        ],
        [
            two_s * (i * k - j * r),
            two_s * (j * k + i * r),
            1.0 - two_s * (i * i + j * j),
        ],
    ]
}

/// Axis-angle -> rotation matrix (through the quaternion, as the reference does).
pub fn axis_angle_to_matrix(aa: [f32; 3]) -> Mat3 {
    quaternion_to_matrix(axis_angle_to_quaternion(aa))
}

/// Joints' axis-angles `[joints * 3]` -> their rotation matrices, row-major, `[joints * 9]`:
/// how poses are compared (axis-angle near π is ill-conditioned, the matrix is not).
pub fn axis_angles_to_matrices(poses: &[f32]) -> Vec<f32> {
    poses
        .chunks_exact(3)
        .flat_map(|a| {
            axis_angle_to_matrix([a[0], a[1], a[2]])
                .into_iter()
                .flatten()
        })
        .collect()
}

fn sqrt_positive_part(x: f32) -> f32 {
    if x > 0.0 { x.sqrt() } else { 0.0 }
}

/// `a` with the sign of `b`, where a negative zero counts as non-negative.
fn copysign(a: f32, b: f32) -> f32 {
    if (a < 0.0) != (b < 0.0) { -a } else { a }
}

/// Rotation matrix -> quaternion `(w, x, y, z)`, `w >= 0` (old pytorch3d variant: square
/// roots of the diagonal combinations, vector signs copied from the off-diagonal differences).
pub fn matrix_to_quaternion(m: &Mat3) -> [f32; 4] {
    let (m00, m11, m22) = (m[0][0], m[1][1], m[2][2]);
    let w = 0.5 * sqrt_positive_part(1.0 + m00 + m11 + m22);
    let x = 0.5 * sqrt_positive_part(1.0 + m00 - m11 - m22);
    let y = 0.5 * sqrt_positive_part(1.0 - m00 + m11 - m22);
    let z = 0.5 * sqrt_positive_part(1.0 - m00 - m11 + m22);
    [
        w,
        copysign(x, m[2][1] - m[1][2]),
        copysign(y, m[0][2] - m[2][0]),
        copysign(z, m[1][0] - m[0][1]),
    ]
}

/// Rotation matrix -> unit quaternion `(w, x, y, z)`, `w >= 0`, by Shepperd's method (the
/// largest of `w, x, y, z` from the diagonal, the rest from off-diagonal sums): accurate for
/// every rotation, unlike the reference's variant near 0 and π. Used by the `stream` model,
/// whose outputs need not reproduce the official rounding.
pub fn matrix_to_quaternion_stable(m: &Mat3) -> [f32; 4] {
    let (m00, m11, m22) = (m[0][0], m[1][1], m[2][2]);
    let tr = m00 + m11 + m22;
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m00 > m11 && m00 > m22 {
        let s = (1.0 + m00 - m11 - m22).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m11 > m22 {
        let s = (1.0 + m11 - m00 - m22).sqrt() * 2.0;
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = (1.0 + m22 - m00 - m11).sqrt() * 2.0;
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// 6D -> axis-angle through [`matrix_to_quaternion_stable`].
pub fn rot6d_to_axis_angle_stable(d: [f32; 6]) -> [f32; 3] {
    quaternion_to_axis_angle(matrix_to_quaternion_stable(&rot6d_to_matrix(d)))
}

/// Quaternion `(w, x, y, z)` -> axis-angle; the angle lies in `[0, π]` when `w >= 0`.
pub fn quaternion_to_axis_angle(q: [f32; 4]) -> [f32; 3] {
    let n = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let half = n.atan2(q[0]);
    let s = sin_half_over_angle(2.0 * half);
    [q[1] / s, q[2] / s, q[3] / s]
}

/// Rotation matrix -> axis-angle (through the quaternion).
pub fn matrix_to_axis_angle(m: &Mat3) -> [f32; 3] {
    quaternion_to_axis_angle(matrix_to_quaternion(m))
}

/// Rotation matrix -> 6D: the first two rows.
pub fn matrix_to_rot6d(m: &Mat3) -> [f32; 6] {
    [m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2]]
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// 6D (any two vectors) -> rotation matrix by Gram-Schmidt: rows `b1`, `b2`, `b1 × b2`.
pub fn rot6d_to_matrix(d: [f32; 6]) -> Mat3 {
    let a1 = [d[0], d[1], d[2]];
    let a2 = [d[3], d[4], d[5]];
    let b1 = normalize(a1);
    let dot = b1[0] * a2[0] + b1[1] * a2[1] + b1[2] * a2[2];
    let b2 = normalize([
        a2[0] - dot * b1[0],
        a2[1] - dot * b1[1],
        a2[2] - dot * b1[2],
    ]);
    let b3 = [
        b1[1] * b2[2] - b1[2] * b2[1],
        b1[2] * b2[0] - b1[0] * b2[2],
        b1[0] * b2[1] - b1[1] * b2[0],
    ];
    [b1, b2, b3]
}

/// 6D -> axis-angle (the decoding path of the reference at test time).
pub fn rot6d_to_axis_angle(d: [f32; 6]) -> [f32; 3] {
    matrix_to_axis_angle(&rot6d_to_matrix(d))
}

/// Axis-angle -> 6D.
pub fn axis_angle_to_rot6d(aa: [f32; 3]) -> [f32; 6] {
    matrix_to_rot6d(&axis_angle_to_matrix(aa))
}

fn flat(m: &Mat3) -> [f32; 9] {
    [
        m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
    ]
}

fn unflat(v: &[f32]) -> Mat3 {
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// Maps `f` over the rotations of `t`, whose last `in_dims.len()` dims equal `in_dims`; the
/// result replaces them with `out_dims`.
fn map_rows<const I: usize, const O: usize>(
    t: &Tensor,
    in_dims: &[usize],
    out_dims: &[usize],
    f: impl Fn(&[f32; I]) -> [f32; O],
) -> Result<Tensor> {
    let dims = t.dims();
    if dims.len() < in_dims.len() || &dims[dims.len() - in_dims.len()..] != in_dims {
        candle_core::bail!("expected a tensor [..., {in_dims:?}], got {dims:?}");
    }
    let lead = &dims[..dims.len() - in_dims.len()];
    let data = t
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let mut out = Vec::with_capacity(data.len() / I * O);
    for row in data.chunks_exact(I) {
        let mut a = [0f32; I];
        a.copy_from_slice(row);
        out.extend_from_slice(&f(&a));
    }
    let mut shape = lead.to_vec();
    shape.extend_from_slice(out_dims);
    Tensor::from_vec(out, shape, t.device())
}

/// `[..., 3]` axis-angle -> `[..., 4]` quaternion.
pub fn axis_angle_to_quaternion_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<3, 4>(t, &[3], &[4], |a| axis_angle_to_quaternion(*a))
}

/// `[..., 3]` axis-angle -> `[..., 3, 3]` matrix.
pub fn axis_angle_to_matrix_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<3, 9>(t, &[3], &[3, 3], |a| flat(&axis_angle_to_matrix(*a)))
}

/// `[..., 4]` quaternion -> `[..., 3, 3]` matrix.
pub fn quaternion_to_matrix_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<4, 9>(t, &[4], &[3, 3], |q| flat(&quaternion_to_matrix(*q)))
}

/// `[..., 4]` quaternion -> `[..., 3]` axis-angle.
pub fn quaternion_to_axis_angle_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<4, 3>(t, &[4], &[3], |q| quaternion_to_axis_angle(*q))
}

/// `[..., 3, 3]` matrix -> `[..., 4]` quaternion.
pub fn matrix_to_quaternion_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<9, 4>(t, &[3, 3], &[4], |m| matrix_to_quaternion(&unflat(m)))
}

/// `[..., 3, 3]` matrix -> `[..., 3]` axis-angle.
pub fn matrix_to_axis_angle_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<9, 3>(t, &[3, 3], &[3], |m| matrix_to_axis_angle(&unflat(m)))
}

/// `[..., 3, 3]` matrix -> `[..., 6]` (first two rows).
pub fn matrix_to_rot6d_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<9, 6>(t, &[3, 3], &[6], |m| matrix_to_rot6d(&unflat(m)))
}

/// `[..., 6]` -> `[..., 3, 3]` (Gram-Schmidt).
pub fn rot6d_to_matrix_t(t: &Tensor) -> Result<Tensor> {
    map_rows::<6, 9>(t, &[6], &[3, 3], |d| flat(&rot6d_to_matrix(*d)))
}

/// Differentiable `[..., 6]` -> `[..., 3, 3]` for training losses (same maths as
/// [`rot6d_to_matrix`]).
pub fn rot6d_to_matrix_diff(t: &Tensor) -> Result<Tensor> {
    let last = t.rank() - 1;
    let a1 = t.narrow(last, 0, 3)?;
    let a2 = t.narrow(last, 3, 3)?;
    let norm = |v: &Tensor| -> Result<Tensor> {
        v.broadcast_div(&v.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(1e-12)?)
    };
    let b1 = norm(&a1)?;
    let dot = (&b1 * &a2)?.sum_keepdim(D::Minus1)?;
    let b2 = norm(&(a2 - b1.broadcast_mul(&dot)?)?)?;
    let c = |v: &Tensor, i: usize| v.narrow(last, i, 1);
    let b3 = Tensor::cat(
        &[
            ((c(&b1, 1)? * c(&b2, 2)?)? - (c(&b1, 2)? * c(&b2, 1)?)?)?,
            ((c(&b1, 2)? * c(&b2, 0)?)? - (c(&b1, 0)? * c(&b2, 2)?)?)?,
            ((c(&b1, 0)? * c(&b2, 1)?)? - (c(&b1, 1)? * c(&b2, 0)?)?)?,
        ],
        last,
    )?;
    Tensor::stack(&[b1, b2, b3], last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_axis_angle_is_identity_6d() {
        assert_eq!(
            axis_angle_to_rot6d([0.0; 3]),
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
    }

    #[test]
    fn stable_conversion_round_trips_near_pi_and_zero() {
        for aa in [
            [0.3f32, -1.1, 0.7],
            [std::f32::consts::PI - 1e-4, 0.0, 0.0],
            [2.2, 2.2, 0.0001],
            [1e-7, 0.0, 0.0],
            [0.0, std::f32::consts::PI, 0.0],
        ] {
            let m = axis_angle_to_matrix(aa);
            let back =
                axis_angle_to_matrix(quaternion_to_axis_angle(matrix_to_quaternion_stable(&m)));
            for (r, b) in m.iter().zip(&back) {
                for (x, y) in r.iter().zip(b) {
                    assert!((x - y).abs() < 1e-5, "{aa:?}");
                }
            }
        }
    }

    #[test]
    fn matrix_round_trip() {
        let aa = [0.3f32, -1.1, 0.7];
        let back = matrix_to_axis_angle(&axis_angle_to_matrix(aa));
        for k in 0..3 {
            assert!((aa[k] - back[k]).abs() < 1e-5, "{aa:?} vs {back:?}");
        }
    }
}
