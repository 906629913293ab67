//! A figure: one [`Chart`] rendered by `plotters` to SVG and to a PNG at twice the SVG's pixel
//! size, its text set in DejaVu Sans embedded in the binary (nothing depends on the fonts a
//! machine has). Rendering is deterministic: the same figure gives the same bytes.

use super::charts::Chart;
use super::style::{rgb, WHITE};
use crate::error::{Error, Result};
use crate::fsutil::{write_atomic, write_atomic_with};
use image::RgbImage;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// Pixels of the PNG per pixel of the SVG.
pub const PNG_SCALE: f64 = 2.0;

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
