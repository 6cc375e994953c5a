//! A small SVG writer for figures: text, rectangles, lines and embedded PNG images, in pixel
//! coordinates. The document is self-contained (images are `data:` URIs), so it opens in any
//! browser or vector editor, and `raster::png` draws the same document with the shipped font.

use base64::Engine as _;
use std::fmt::Write as _;

/// The font every figure names; `raster` ships it, browsers fall back to their sans-serif.
pub const FONT_FAMILY: &str = "DejaVu Sans, sans-serif";

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

#[derive(Debug, Clone, Copy)]
pub struct TextStyle {
    pub size: f64,
    pub anchor: Anchor,
    pub bold: bool,
    pub colour: &'static str,
    /// Rotated 90° counter-clockwise about its anchor point (a vertical axis label).
    pub vertical: bool,
}

impl TextStyle {
    pub const fn new(size: f64) -> TextStyle {
        TextStyle { size, anchor: Anchor::Start, bold: false, colour: "#222", vertical: false }
    }
    pub const fn middle(self) -> TextStyle {
        TextStyle { anchor: Anchor::Middle, ..self }
    }
    pub const fn end(self) -> TextStyle {
        TextStyle { anchor: Anchor::End, ..self }
    }
    pub const fn bold(self) -> TextStyle {
        TextStyle { bold: true, ..self }
    }
    pub const fn vertical(self) -> TextStyle {
        TextStyle { vertical: true, ..self }
    }
    pub const fn colour(self, colour: &'static str) -> TextStyle {
        TextStyle { colour, ..self }
    }
}

pub struct Svg {
    width: f64,
    height: f64,
    body: String,
}

impl Svg {
    /// A white page of `width` × `height` pixels.
    pub fn new(width: f64, height: f64) -> Svg {
        let mut svg = Svg { width, height, body: String::new() };
        svg.rect(0.0, 0.0, width, height, "#ffffff", None);
        svg
    }

    pub fn width(&self) -> f64 {
        self.width
    }

    pub fn height(&self) -> f64 {
        self.height
    }

    /// `y` is the text's baseline.
    pub fn text(&mut self, x: f64, y: f64, text: &str, style: TextStyle) {
        let anchor = match style.anchor {
            Anchor::Start => "start",
            Anchor::Middle => "middle",
            Anchor::End => "end",
        };
        let weight = if style.bold { " font-weight=\"bold\"" } else { "" };
        let rotate = if style.vertical { format!(" transform=\"rotate(-90 {x:.1} {y:.1})\"") } else { String::new() };
        let _ = writeln!(
            self.body,
            "<text x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"{size:.1}\" text-anchor=\"{anchor}\" fill=\"{colour}\"{weight}{rotate}>{text}</text>",
            size = style.size,
            colour = style.colour,
            text = escape(text),
        );
    }

    pub fn rect(&mut self, x: f64, y: f64, width: f64, height: f64, fill: &str, stroke: Option<&str>) {
        let stroke = stroke.map_or(String::new(), |s| format!(" stroke=\"{s}\" stroke-width=\"1\""));
        let _ = writeln!(
            self.body,
            "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{width:.1}\" height=\"{height:.1}\" fill=\"{fill}\"{stroke}/>"
        );
    }

    pub fn line(&mut self, from: (f64, f64), to: (f64, f64), stroke: &str, width: f64) {
        let _ = writeln!(
            self.body,
            "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"{stroke}\" stroke-width=\"{width:.1}\"/>",
            from.0, from.1, to.0, to.1
        );
    }

    /// A polyline or, with `fill`, a closed polygon.
    pub fn path(&mut self, points: &[(f64, f64)], stroke: &str, width: f64, fill: Option<&str>) {
        let mut d = String::new();
        for (i, (x, y)) in points.iter().enumerate() {
            let _ = write!(d, "{}{x:.1},{y:.1}", if i == 0 { "M" } else { " L" });
        }
        if fill.is_some() {
            d.push_str(" Z");
        }
        let _ = writeln!(
            self.body,
            "<path d=\"{d}\" stroke=\"{stroke}\" stroke-width=\"{width:.1}\" fill=\"{}\"/>",
            fill.unwrap_or("none")
        );
    }

    /// A PNG drawn into the box; `pixelated` keeps the pixels square when scaled up (measured
    /// data), otherwise it is smoothed (a colour ramp).
    pub fn png_image(&mut self, x: f64, y: f64, width: f64, height: f64, png: &[u8], pixelated: bool) {
        // As a style: resvg takes `pixelated` only from CSS, as the SVG 2 spec has it.
        let rendering = if pixelated { " style=\"image-rendering:pixelated\"" } else { "" };
        let data = base64::engine::general_purpose::STANDARD.encode(png);
        let _ = writeln!(
            self.body,
            "<image x=\"{x:.1}\" y=\"{y:.1}\" width=\"{width:.1}\" height=\"{height:.1}\" preserveAspectRatio=\"none\"{rendering} href=\"data:image/png;base64,{data}\"/>"
        );
    }

    pub fn finish(self) -> String {
        format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"{FONT_FAMILY}\">\n{body}</svg>\n",
            w = self.width.ceil(),
            h = self.height.ceil(),
            body = self.body
        )
    }
}

pub fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped_and_the_document_is_closed() {
        let mut svg = Svg::new(100.0, 50.0);
        svg.text(10.0, 20.0, "ΔE < 1 & \"p95\"", TextStyle::new(12.0).middle().bold());
        let doc = svg.finish();
        assert!(doc.starts_with("<svg") && doc.trim_end().ends_with("</svg>"));
        assert!(doc.contains(">ΔE &lt; 1 &amp; &quot;p95&quot;</text>"), "{doc}");
        assert!(doc.contains("text-anchor=\"middle\"") && doc.contains("font-weight=\"bold\""));
    }
}
