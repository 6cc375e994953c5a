//! Small 3-vector helpers for world-space geometry (directions and points as `[f64; 3]`), and
//! their four-lane form: the tracer follows four samples at once, each step a loop over lanes
//! of the scalar code that the compiler turns into vector instructions.

pub type Vec3 = [f64; 3];

/// Samples traced at once: AVX2's four f64 lanes.
pub const LANES: usize = 4;
/// One number per lane.
pub type Lanes = [f64; LANES];
/// One vector per lane, component-major (x of every lane, then y, then z), the layout vector
/// instructions load.
pub type Vectors = [Lanes; 3];

// These build lane arrays by plain loops: `std::array::from_fn` goes through a call the
// compiler did not inline into the AVX2 tracer.
#[inline(always)]
pub fn lanes(mut f: impl FnMut(usize) -> f64) -> Lanes {
    let mut out = [0.0; LANES];
    for (l, value) in out.iter_mut().enumerate() {
        *value = f(l);
    }
    out
}

/// A condition per lane.
#[inline(always)]
pub fn mask(mut f: impl FnMut(usize) -> bool) -> [bool; LANES] {
    let mut out = [false; LANES];
    for (l, value) in out.iter_mut().enumerate() {
        *value = f(l);
    }
    out
}

/// Lane `l` of `v`.
#[inline(always)]
pub fn lane(v: &Vectors, l: usize) -> Vec3 {
    [v[0][l], v[1][l], v[2][l]]
}

#[inline(always)]
pub fn set_lane(v: &mut Vectors, l: usize, x: Vec3) {
    (v[0][l], v[1][l], v[2][l]) = (x[0], x[1], x[2]);
}

/// `f` of every lane.
#[inline(always)]
pub fn vectors(mut f: impl FnMut(usize) -> Vec3) -> Vectors {
    let mut v = [[0.0; LANES]; 3];
    for l in 0..LANES {
        set_lane(&mut v, l, f(l));
    }
    v
}

/// The same vector in every lane.
#[inline(always)]
pub fn splat(x: Vec3) -> Vectors {
    [[x[0]; LANES], [x[1]; LANES], [x[2]; LANES]]
}

#[inline(always)]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub fn scale(a: Vec3, k: f64) -> Vec3 {
    [a[0] * k, a[1] * k, a[2] * k]
}

#[inline(always)]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline(always)]
pub fn length(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

#[inline(always)]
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
    #[inline(always)]
    pub fn around(normal: Vec3) -> Frame {
        let (tangent, bitangent) = crate::acquisition::geometry::tangent_frame(normal);
        Frame { tangent, bitangent, normal }
    }
    #[inline(always)]
    pub fn to_local(&self, v: Vec3) -> Vec3 {
        [dot(v, self.tangent), dot(v, self.bitangent), dot(v, self.normal)]
    }
    #[inline(always)]
    pub fn to_world(&self, v: Vec3) -> Vec3 {
        add(add(scale(self.tangent, v[0]), scale(self.bitangent, v[1])), scale(self.normal, v[2]))
    }
}
