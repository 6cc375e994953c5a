//! The colour map and PNG encoding that figures and previews share.

/// Perceptually ordered colour map (viridis control points, linearly interpolated).
const VIRIDIS: [[f64; 3]; 6] = [
    [0.267, 0.005, 0.329],
    [0.254, 0.265, 0.530],
    [0.164, 0.471, 0.558],
    [0.134, 0.659, 0.518],
    [0.478, 0.821, 0.317],
    [0.993, 0.906, 0.144],
];

pub fn viridis(t: f64) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let x = t * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let mut rgb = [0u8; 3];
    for c in 0..3 {
        rgb[c] = ((VIRIDIS[i][c] * (1.0 - f) + VIRIDIS[i + 1][c] * f) * 255.0).round() as u8;
    }
    rgb
}

/// 8-bit sRGB PNG from packed RGB bytes.
pub fn encode_rgb_png(pixels: &[u8], width: usize, height: usize) -> Vec<u8> {
    encode_png(pixels, width, height, png::ColorType::Rgb)
}

/// 8-bit PNG of packed pixels of `color` (RGB or RGBA), deflated at zlib level 1. The png
/// crate's default (level 6) took 35 % of the main job's sparse capture on its preview's 145
/// tiles (1.48 s → 0.90 s with level 1, for a 4 % larger capture artifact); its `Fast`
/// (fdeflate) is no faster here and 23 % larger.
pub fn encode_png(pixels: &[u8], width: usize, height: usize, color: png::ColorType) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(color);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_deflate_compression(png::DeflateCompression::Level(1));
    let mut writer = encoder.write_header().expect("PNG header into memory");
    writer.write_image_data(pixels).expect("PNG data into memory");
    writer.finish().expect("PNG into memory");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_map_ends_and_png_signature() {
        assert_eq!(viridis(0.0), [68, 1, 84]);
        assert_eq!(viridis(1.0), [253, 231, 37]);
        assert_eq!(viridis(f64::NAN), viridis(0.0));
        let png = encode_rgb_png(&[0; 6 * 6 * 3], 6, 6);
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let decoder = png::Decoder::new(std::io::Cursor::new(png));
        let reader = decoder.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), (6, 6));
    }
}
