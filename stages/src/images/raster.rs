//! SVG figures drawn to PNG with resvg, using only the fonts shipped in `stages/data/fonts`
//! (DejaVu Sans, Bitstream Vera licence): no system font is looked up, so a figure's pixels are
//! the same on every machine and its text renders where no fonts are installed.

use resvg::usvg;
use std::sync::LazyLock;

const REGULAR: &[u8] = include_bytes!("../../data/fonts/DejaVuSans.ttf");
const BOLD: &[u8] = include_bytes!("../../data/fonts/DejaVuSans-Bold.ttf");

static FONTS: LazyLock<usvg::FontdbResolver> = LazyLock::new(|| {
    usvg::FontdbResolver::new(|| {
        let mut db = usvg::fontdb::Database::new();
        db.load_font_data(REGULAR.to_vec());
        db.load_font_data(BOLD.to_vec());
        db.set_sans_serif_family("DejaVu Sans");
        db
    })
});

/// The PNG (8-bit RGBA) of an SVG document, at its own pixel size.
pub fn png(svg: &str) -> Result<Vec<u8>, String> {
    let options = usvg::Options { font_family: "DejaVu Sans".into(), ..usvg::Options::default() };
    let resolvers = usvg::Resolvers { font: &*FONTS, ..usvg::Resolvers::default() };
    let tree = usvg::Tree::from_str(svg, &options, &resolvers).map_err(|e| format!("figure SVG: {e}"))?;
    let size = tree.size().to_int_size();
    let mut pixmap = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| format!("figure of {} × {} pixels cannot be drawn", size.width(), size.height()))?;
    resvg::render(&tree, resvg::tiny_skia::Transform::default(), &mut pixmap.as_mut());
    let (width, height) = (pixmap.width() as usize, pixmap.height() as usize);
    Ok(super::heatmap::encode_png(&pixmap.take_demultiplied(), width, height, png::ColorType::Rgba))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::images::svg::{Svg, TextStyle};

    fn decoded(png_bytes: &[u8]) -> (u32, u32, Vec<u8>) {
        let mut reader = png::Decoder::new(std::io::Cursor::new(png_bytes)).read_info().unwrap();
        let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut pixels).unwrap();
        (info.width, info.height, pixels)
    }

    /// Text is drawn with the shipped font: a page with a word has dark pixels where the blank
    /// page has none, and the same document gives the same bytes twice.
    #[test]
    fn text_renders_with_the_shipped_font_and_deterministically() {
        let blank = png(&Svg::new(120.0, 40.0).finish()).unwrap();
        let mut page = Svg::new(120.0, 40.0);
        page.text(10.0, 28.0, "λ 450 nm", TextStyle::new(20.0).bold());
        let doc = page.finish();
        let words = png(&doc).unwrap();
        assert_eq!(words, png(&doc).unwrap());
        let dark = |bytes: &[u8]| decoded(bytes).2.chunks(4).filter(|p| p[0] < 128).count();
        assert_eq!(dark(&blank), 0);
        // About a third of the 100 × 20 px the text covers (measured 600–900 at 20 px).
        let inked = dark(&words);
        assert!((300..1500).contains(&inked), "{inked} dark pixels");
        assert_eq!(decoded(&words).0, 120);
    }

    #[test]
    fn embedded_images_are_drawn() {
        let red = crate::images::heatmap::encode_rgb_png(&[255, 0, 0].repeat(4), 2, 2);
        let mut page = Svg::new(20.0, 20.0);
        page.png_image(0.0, 0.0, 20.0, 20.0, &red, true);
        let (w, h, pixels) = decoded(&png(&page.finish()).unwrap());
        assert_eq!((w, h), (20, 20));
        assert!(pixels.chunks(4).all(|p| p == [255, 0, 0, 255]));
    }

    /// Measured data keep square cells when enlarged: no colour between a red and a blue cell.
    #[test]
    fn pixelated_images_are_not_interpolated() {
        let two = crate::images::heatmap::encode_rgb_png(&[255, 0, 0, 0, 0, 255], 2, 1);
        let mut page = Svg::new(20.0, 10.0);
        page.png_image(0.0, 0.0, 20.0, 10.0, &two, true);
        let (_, _, pixels) = decoded(&png(&page.finish()).unwrap());
        let row: Vec<&[u8]> = pixels.chunks(4).skip(5 * 20).take(20).collect();
        assert!(row[..10].iter().all(|p| *p == [255, 0, 0, 255]), "{row:?}");
        assert!(row[10..].iter().all(|p| *p == [0, 0, 255, 255]), "{row:?}");
    }
}
