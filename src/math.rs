//! Small fixed-size 3D math: vectors and unit quaternions (w, x, y, z), Hamilton product, in f64.
//!
//! The conventions are those of the official AnyTop preprocessing (Holden's `Quaternions`): `q * v` rotates
//! a vector, rotation matrices act on column vectors, and a joint's global rotation is `G_parent * R_local`.

use std::ops::{Add, Mul, Neg, Sub};

pub type Vec3 = [f64; 3];

#[inline]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
#[inline]
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// A quaternion `w + xi + yj + zk`. Rotations are unit quaternions; `-q` (see [`Quat::inverse`]) is the conjugate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quat {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Quat {
    pub const IDENTITY: Quat = Quat { w: 1.0, x: 0.0, y: 0.0, z: 0.0 };

    pub fn new(w: f64, x: f64, y: f64, z: f64) -> Self {
        Quat { w, x, y, z }
    }
    pub fn to_array(self) -> [f64; 4] {
        [self.w, self.x, self.y, self.z]
    }
    pub fn from_array(a: [f64; 4]) -> Self {
        Quat::new(a[0], a[1], a[2], a[3])
    }

    /// Rotation of `angle` radians about the unit `axis`.
    pub fn from_angle_axis(angle: f64, axis: Vec3) -> Self {
        let (s, c) = (angle * 0.5).sin_cos();
        Quat::new(c, axis[0] * s, axis[1] * s, axis[2] * s)
    }

    /// Conjugate (the inverse of a unit quaternion).
    pub fn inverse(self) -> Self {
        Quat::new(self.w, -self.x, -self.y, -self.z)
    }

    pub fn norm(self) -> f64 {
        (self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    pub fn normalized(self) -> Self {
        let n = self.norm();
        Quat::new(self.w / n, self.x / n, self.y / n, self.z / n)
    }

    /// Rotate a vector: `q v q*`.
    #[inline]
    pub fn rotate(self, v: Vec3) -> Vec3 {
        // v + 2w (u x v) + 2 u x (u x v), u = (x, y, z)
        let u = [self.x, self.y, self.z];
        let t = scale(cross(u, v), 2.0);
        add(add(v, scale(t, self.w)), cross(u, t))
    }

    /// The shortest-arc rotation taking direction `a` to direction `b` (Holden's `Quaternions.between`).
    /// For opposite directions, where that formula gives 0/0 (a character facing exactly -Z: NaN in the
    /// reference), it returns the half turn about the axis perpendicular to `a` nearest to +Y.
    pub fn between(a: Vec3, b: Vec3) -> Self {
        let c = cross(a, b);
        let len = (dot(a, a) * dot(b, b)).sqrt();
        let w = len + dot(a, b);
        if w <= 1e-12 * len.max(1e-300) {
            let up = [0.0, 1.0, 0.0];
            let mut axis = sub(up, scale(a, dot(a, up) / dot(a, a).max(1e-300)));
            if norm(axis) < 1e-9 {
                axis = cross(a, [1.0, 0.0, 0.0]);
            }
            let axis = scale(axis, 1.0 / norm(axis));
            return Quat::new(0.0, axis[0], axis[1], axis[2]);
        }
        Quat::new(w, c[0], c[1], c[2]).normalized()
    }

    /// Rotation matrix `R` (row-major) with `R v == q.rotate(v)`. Unit quaternion assumed.
    pub fn to_matrix(self) -> [[f64; 3]; 3] {
        let Quat { w, x, y, z } = self;
        let (x2, y2, z2) = (x + x, y + y, z + z);
        let (xx, yy, wx) = (x * x2, y * y2, w * x2);
        let (xy, yz, wy) = (x * y2, y * z2, w * y2);
        let (xz, zz, wz) = (x * z2, z * z2, w * z2);
        [[1.0 - (yy + zz), xy - wz, xz + wy], [xy + wz, 1.0 - (xx + zz), yz - wx], [xz - wy, yz + wx, 1.0 - (xx + yy)]]
    }

    /// The continuous 6D representation used by AnyTop: the first two COLUMNS of the rotation matrix,
    /// `[R00, R10, R20, R01, R11, R21]`.
    pub fn to_cont6d(self) -> [f64; 6] {
        let m = self.to_matrix();
        [m[0][0], m[1][0], m[2][0], m[0][1], m[1][1], m[2][1]]
    }

    /// Quaternion from a proper rotation matrix (row-major), numerically stable branch selection.
    pub fn from_matrix(m: [[f64; 3]; 3]) -> Self {
        let tr = m[0][0] + m[1][1] + m[2][2];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            Quat::new(0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
        } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
            let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
            Quat::new((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
        } else if m[1][1] > m[2][2] {
            let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
            Quat::new((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
        } else {
            let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
            Quat::new((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
        };
        q.normalized()
    }

    /// Inverse of [`Quat::to_cont6d`]: Gram-Schmidt on the two stored columns, third column by cross product.
    pub fn from_cont6d(d: [f64; 6]) -> Self {
        let a1 = [d[0], d[1], d[2]];
        let a2 = [d[3], d[4], d[5]];
        let n1 = norm(a1).max(1e-12);
        let b1 = scale(a1, 1.0 / n1);
        let p = sub(a2, scale(b1, dot(b1, a2)));
        let b2 = scale(p, 1.0 / norm(p).max(1e-12));
        let b3 = cross(b1, b2);
        Quat::from_matrix([[b1[0], b2[0], b3[0]], [b1[1], b2[1], b3[1]], [b1[2], b2[2], b3[2]]])
    }

    /// Holden's `Quaternions.log`: half-angle axis vector of the quaternion brought to the w >= 0 hemisphere.
    pub fn log(self) -> Vec3 {
        let q = self.normalized();
        let q = if q.w < 0.0 { -q } else { q };
        let v = [q.x, q.y, q.z];
        let len = norm(v);
        let k = len.atan2(q.w) / (len + 1e-10);
        scale(v, k)
    }

    /// Holden's `Quaternions.exp` of a half-angle axis vector, normalised.
    pub fn exp(v: Vec3) -> Self {
        let mut ts = norm(v);
        if ts == 0.0 {
            ts = 0.001;
        }
        let ls = ts.sin() / ts;
        Quat::new(ts.cos(), v[0] * ls, v[1] * ls, v[2] * ls).normalized()
    }
}

impl Mul for Quat {
    type Output = Quat;
    #[inline]
    fn mul(self, o: Quat) -> Quat {
        Quat::new(
            self.w * o.w - self.x * o.x - self.y * o.y - self.z * o.z,
            self.w * o.x + self.x * o.w + self.y * o.z - self.z * o.y,
            self.w * o.y - self.x * o.z + self.y * o.w + self.z * o.x,
            self.w * o.z + self.x * o.y - self.y * o.x + self.z * o.w,
        )
    }
}

impl Neg for Quat {
    type Output = Quat;
    fn neg(self) -> Quat {
        Quat::new(-self.w, -self.x, -self.y, -self.z)
    }
}

impl Add for Quat {
    type Output = Quat;
    fn add(self, o: Quat) -> Quat {
        Quat::new(self.w + o.w, self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl Sub for Quat {
    type Output = Quat;
    fn sub(self, o: Quat) -> Quat {
        Quat::new(self.w - o.w, self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

/// An Euler-angle axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub fn unit(self) -> Vec3 {
        match self {
            Axis::X => [1.0, 0.0, 0.0],
            Axis::Y => [0.0, 1.0, 0.0],
            Axis::Z => [0.0, 0.0, 1.0],
        }
    }
    pub fn letter(self) -> char {
        match self {
            Axis::X => 'X',
            Axis::Y => 'Y',
            Axis::Z => 'Z',
        }
    }
}

/// BVH Euler rotation: channels `a b c` with angles (degrees) in that order give `R = R_a R_b R_c`.
pub fn euler_to_quat(order: &[Axis; 3], degrees: [f64; 3]) -> Quat {
    let mut q = Quat::IDENTITY;
    for (ax, d) in order.iter().zip(degrees) {
        q = q * Quat::from_angle_axis(d.to_radians(), ax.unit());
    }
    q
}

/// Inverse of [`euler_to_quat`]: angles in degrees for the given channel order. Works for any of the six
/// proper Tait-Bryan orders (BVH never uses repeated axes).
pub fn quat_to_euler(order: &[Axis; 3], q: Quat) -> [f64; 3] {
    let m = q.to_matrix();
    let idx = |a: Axis| match a {
        Axis::X => 0usize,
        Axis::Y => 1,
        Axis::Z => 2,
    };
    let (i, j, k) = (idx(order[0]), idx(order[1]), idx(order[2]));
    // sign of the permutation (i, j, k): +1 for cyclic orders.
    let sign = if (j + 3 - i) % 3 == 1 { 1.0 } else { -1.0 };
    // R = R_i(a) R_j(b) R_k(c): m[i][k] = sign * sin(b)
    let sb = (sign * m[i][k]).clamp(-1.0, 1.0);
    let b = sb.asin();
    let (a, c);
    if sb.abs() < 1.0 - 1e-12 {
        a = (-sign * m[j][k]).atan2(m[k][k]);
        c = (-sign * m[i][j]).atan2(m[i][i]);
    } else {
        // gimbal lock: put everything into the first angle
        a = (sign * m[k][j]).atan2(m[j][j]);
        c = 0.0;
    }
    [a.to_degrees(), b.to_degrees(), c.to_degrees()]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Quat, b: Quat) -> bool {
        let d = (a - b).norm().min((a + b).norm());
        d < 1e-9
    }

    #[test]
    fn euler_round_trip_all_orders() {
        use Axis::*;
        let orders = [[X, Y, Z], [X, Z, Y], [Y, X, Z], [Y, Z, X], [Z, X, Y], [Z, Y, X]];
        for o in &orders {
            for ang in [[10.0, -35.0, 120.0], [-170.0, 80.0, 5.0], [0.0, 0.0, 0.0], [45.0, 89.0, -30.0]] {
                let q = euler_to_quat(o, ang);
                let back = euler_to_quat(o, quat_to_euler(o, q));
                assert!(close(q, back), "order {o:?} angles {ang:?}");
            }
        }
    }

    #[test]
    fn cont6d_round_trip_and_between() {
        let q = euler_to_quat(&[Axis::Z, Axis::X, Axis::Y], [30.0, -60.0, 100.0]);
        assert!(close(Quat::from_cont6d(q.to_cont6d()), q));
        let a = [0.3, 0.0, -1.0];
        let r = Quat::between(a, [0.0, 0.0, 1.0]);
        let v = r.rotate(scale(a, 1.0 / norm(a)));
        assert!((v[2] - 1.0).abs() < 1e-12 && v[0].abs() < 1e-12);
        // opposite directions: a half turn about Y, no NaN
        let r = Quat::between([0.0, 0.0, -1.0], [0.0, 0.0, 1.0]);
        let v = r.rotate([0.0, 0.0, -1.0]);
        assert!((v[2] - 1.0).abs() < 1e-12 && r.y.abs() > 0.99, "{r:?}");
    }

    #[test]
    fn log_exp_inverse() {
        let q = euler_to_quat(&[Axis::X, Axis::Y, Axis::Z], [20.0, 30.0, -40.0]);
        assert!(close(Quat::exp(q.log()), q));
    }
}
