//! How every figure looks: its colours (the Okabe–Ito palette, safe for colour-blind
//! readers), and DejaVu Sans, embedded in the binary and measured for layout.

use plotters::prelude::*;
use plotters::style::{FontDesc, FontStyle};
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
