//! False-colour PNG images of matrices, for people to look at (e.g. a Donaldson matrix).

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

/// Encodes a row-major matrix as a PNG, each cell `cell` pixels square, first row at the top.
/// Values map logarithmically over `decades` below the maximum, so weak fluorescence shows next
/// to strong reflection; values ≤ 0 and non-finite values are drawn black.
pub fn log_heatmap_png(values: &[f64], rows: usize, columns: usize, cell: usize, decades: f64) -> Vec<u8> {
    let max = values.iter().copied().filter(|v| v.is_finite()).fold(0.0f64, f64::max);
    let (width, height) = (columns * cell, rows * cell);
    let mut pixels = vec![0u8; width * height * 3];
    for r in 0..rows {
        for c in 0..columns {
            let v = values[r * columns + c];
            let rgb = if v > 0.0 && max > 0.0 && v.is_finite() {
                viridis(1.0 + (v / max).log10() / decades)
            } else {
                [0, 0, 0]
            };
            for y in r * cell..(r + 1) * cell {
                for x in c * cell..(c + 1) * cell {
                    pixels[(y * width + x) * 3..][..3].copy_from_slice(&rgb);
                }
            }
        }
    }
    encode_rgb_png(&pixels, width, height)
}

/// A grid of images (`rows` × `columns`, each `width` × `height`, row-major values), drawn in
/// grey on a log scale over `decades` below the largest value; ≤ 0 and non-finite are black.
pub fn log_contact_sheet(images: &[&[f32]], width: usize, height: usize, columns: usize, decades: f64) -> Vec<u8> {
    let rows = images.len().div_ceil(columns.max(1));
    let max = images.iter().flat_map(|i| i.iter()).filter(|v| v.is_finite()).fold(0.0f32, |m, &v| m.max(v)) as f64;
    let sheet_width = columns * width;
    let mut pixels = vec![0u8; sheet_width * rows * height * 3];
    for (n, image) in images.iter().enumerate() {
        let (r, c) = (n / columns, n % columns);
        for y in 0..height {
            for x in 0..width {
                let v = image[y * width + x] as f64;
                let level = if v > 0.0 && v.is_finite() && max > 0.0 {
                    (1.0 + (v / max).log10() / decades).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let offset = ((r * height + y) * sheet_width + c * width + x) * 3;
                pixels[offset..offset + 3].fill((level * 255.0).round() as u8);
            }
        }
    }
    encode_rgb_png(&pixels, sheet_width, rows * height)
}

/// 8-bit sRGB PNG from packed RGB bytes.
pub fn encode_rgb_png(pixels: &[u8], width: usize, height: usize) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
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
        let png = log_heatmap_png(&[1.0, 0.1, 0.0, f64::NAN], 2, 2, 3, 2.0);
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let decoder = png::Decoder::new(std::io::Cursor::new(png));
        let reader = decoder.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), (6, 6));
    }
}
