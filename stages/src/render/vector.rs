//! Small 3-vector helpers for world-space geometry (directions and points as `[f64; 3]`).

pub type Vec3 = [f64; 3];

pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn scale(a: Vec3, k: f64) -> Vec3 {
    [a[0] * k, a[1] * k, a[2] * k]
}

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

pub fn length(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

pub fn normalize(a: Vec3) -> Vec3 {
    scale(a, 1.0 / length(a))
}

/// An orthonormal frame around a normal; `to_local` and `to_world` convert directions.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub tangent: Vec3,
    pub bitangent: Vec3,
    pub normal: Vec3,
}

impl Frame {
    pub fn around(normal: Vec3) -> Frame {
        let (tangent, bitangent) = crate::acquisition::geometry::tangent_frame(normal);
        Frame { tangent, bitangent, normal }
    }
    pub fn to_local(&self, v: Vec3) -> Vec3 {
        [dot(v, self.tangent), dot(v, self.bitangent), dot(v, self.normal)]
    }
    pub fn to_world(&self, v: Vec3) -> Vec3 {
        add(add(scale(self.tangent, v[0]), scale(self.bitangent, v[1])), scale(self.normal, v[2]))
    }
}
