//! Small 3-vector type for light directions and normals (image frame).

use serde::{Deserialize, Serialize};

/// A 3-vector in the image frame: +x right, +y up, +z toward the camera.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vec3 {
    pub x: f32,
    pub y: f32,
    pub z: f32,
}

impl Vec3 {
    #[must_use]
    pub const fn new(x: f32, y: f32, z: f32) -> Self {
        Self { x, y, z }
    }

    #[must_use]
    pub fn dot(self, o: Self) -> f32 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    #[must_use]
    pub fn cross(self, o: Self) -> Self {
        Self::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }

    #[must_use]
    pub fn norm(self) -> f32 {
        self.dot(self).sqrt()
    }

    #[must_use]
    pub fn scale(self, s: f32) -> Self {
        Self::new(self.x * s, self.y * s, self.z * s)
    }

    /// Unit vector in the same direction; `None` for a zero or non-finite vector.
    #[must_use]
    pub fn normalized(self) -> Option<Self> {
        let n = self.norm();
        (n.is_finite() && n > 0.0).then(|| self.scale(1.0 / n))
    }

    #[must_use]
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    #[must_use]
    pub fn to_array(self) -> [f32; 3] {
        [self.x, self.y, self.z]
    }
}

impl std::ops::Add for Vec3 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl std::ops::Sub for Vec3 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

/// Angle between two unit vectors, in degrees; robust near 0 and 180.
#[must_use]
pub fn angle_deg(a: Vec3, b: Vec3) -> f32 {
    let c = a.cross(b).norm();
    let d = a.dot(b);
    c.atan2(d).to_degrees()
}

/// `n` light directions spread evenly over the hemisphere above
/// `min_elevation_deg` (a Fibonacci spiral in equal-area coordinates).
///
/// A stand-in geometry for simulations and tests; real domes bring their own.
#[must_use]
pub fn fibonacci_hemisphere(n: usize, min_elevation_deg: f32) -> Vec<Vec3> {
    let z_min = min_elevation_deg.to_radians().sin();
    let golden = std::f32::consts::PI * (3.0 - 5.0_f32.sqrt());
    (0..n)
        .map(|i| {
            // Equal-area spacing in z over [z_min, 1].
            let t = (i as f32 + 0.5) / n as f32;
            let z = 1.0 - t * (1.0 - z_min);
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f32;
            Vec3::new(r * phi.cos(), r * phi.sin(), z)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_of_orthogonal_vectors_is_90() {
        let a = angle_deg(Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, 1.0));
        assert!((a - 90.0).abs() < 1e-4);
    }

    #[test]
    fn hemisphere_is_unit_and_above_min_elevation() {
        let lights = fibonacci_hemisphere(64, 15.0);
        for l in lights {
            assert!((l.norm() - 1.0).abs() < 1e-5);
            assert!(l.z >= 15f32.to_radians().sin() - 1e-5);
        }
    }
}
