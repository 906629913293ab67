//! A figure: one [`Chart`] rendered by `plotters` to SVG and to a PNG at twice the SVG's pixel
//! size, its text set in DejaVu Sans embedded in the binary (nothing depends on the fonts a
//! machine has). Rendering is deterministic: the same figure gives the same bytes.

use super::charts::Chart;
use crate::error::{Error, Result};
use crate::fsutil::{write_atomic, write_atomic_with};
use image::RgbImage;
use plotters::prelude::*;
use plotters::style::{FontDesc, FontStyle};
use std::path::{Path, PathBuf};
use std::sync::Once;

pub type Color = [u8; 3];

pub const BLACK: Color = [0, 0, 0];
pub const GREY: Color = [120, 120, 120];
pub const LIGHT: Color = [225, 225, 225];
pub const WHITE: Color = [255, 255, 255];

/// A colour-blind-safe palette (Okabe–Ito) for series and classes.
pub const PALETTE: [Color; 8] = [
    [0, 114, 178],
    [230, 159, 0],
    [0, 158, 115],
    [204, 121, 167],
    [213, 94, 0],
    [86, 180, 233],
    [240, 228, 66],
    [0, 0, 0],
];

/// Pixels of the PNG per pixel of the SVG.
pub const PNG_SCALE: f64 = 2.0;

/// The font family every text of a figure is set in; SVG readers without it substitute theirs.
pub const FAMILY: &str = "DejaVu Sans";

pub fn rgb(c: Color) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// DejaVu Sans at `size` (logical pixels) × `scale`.
pub fn font(size: f64, scale: f64) -> FontDesc<'static> {
    static REGISTER: Once = Once::new();
    REGISTER.call_once(|| {
        for (style, bytes) in [
            (FontStyle::Normal, dejavu::sans::regular()),
            (FontStyle::Bold, dejavu::sans::bold()),
        ] {
            if plotters::style::register_font(FAMILY, style, bytes).is_err() {
                unreachable!("the embedded DejaVu Sans parses");
            }
        }
    });
    (FAMILY, size * scale).into_font()
}

/// Width in logical pixels of `text` set at `size`, as the PNG renders it.
pub fn text_width(text: &str, size: f64) -> f64 {
    // Measured at 16× so that rounding to whole pixels costs at most 1/16 px.
    font(size, 16.0)
        .box_size(text)
        .map_or(text.chars().count() as f64 * size, |(w, _)| w as f64 / 16.0)
}

/// A chart and the size it was laid out at.
#[derive(Clone, Debug)]
pub struct Figure {
    pub width: u32,
    pub height: u32,
    pub chart: Chart,
}

impl Figure {
    pub fn new(chart: Chart) -> Figure {
        let (w, h) = chart.size();
        Figure {
            width: w.ceil() as u32,
            height: h.ceil() as u32,
            chart,
        }
    }

    pub fn to_svg(&self) -> Result<String> {
        let mut svg = String::new();
        {
            let root =
                SVGBackend::with_string(&mut svg, (self.width, self.height)).into_drawing_area();
            root.fill(&rgb(WHITE)).map_err(render_error)?;
            self.chart.draw(&root, 1.0).map_err(render_error)?;
            root.present().map_err(render_error)?;
        }
        Ok(svg)
    }

    pub fn to_png(&self) -> Result<RgbImage> {
        let (w, h) = (
            (self.width as f64 * PNG_SCALE) as u32,
            (self.height as f64 * PNG_SCALE) as u32,
        );
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            self.chart.draw(&root, PNG_SCALE).map_err(render_error)?;
            root.present().map_err(render_error)?;
        }
        Ok(RgbImage::from_raw(w, h, buf).expect("the buffer holds w × h pixels"))
    }

    /// Writes `<stem>.png` and `<stem>.svg` atomically; returns both paths.
    pub fn save(&self, stem: &Path) -> Result<[PathBuf; 2]> {
        let png = stem.with_extension("png");
        let svg = stem.with_extension("svg");
        let img = self.to_png()?;
        write_atomic_with(&png, |w| {
            img.write_to(w, image::ImageFormat::Png)
                .map_err(std::io::Error::other)
        })?;
        write_atomic(&svg, self.to_svg()?.as_bytes())?;
        Ok([png, svg])
    }
}

fn render_error(e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("drawing a figure: {e}"))
}
