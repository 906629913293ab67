//! A figure as a list of drawing primitives, rendered to PNG (an 8×8 bitmap font, scaled)
//! and to SVG (real text). Rendering is deterministic: the same figure gives the same bytes.

use crate::error::Result;
use crate::fsutil::{write_atomic, write_atomic_with};
use image::{Rgb, RgbImage};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub type Color = [u8; 3];

pub const BLACK: Color = [0, 0, 0];
pub const GREY: Color = [150, 150, 150];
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

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

#[derive(Clone, Debug)]
enum Item {
    Rect {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        fill: Color,
        stroke: Option<Color>,
    },
    Line {
        from: [f64; 2],
        to: [f64; 2],
        color: Color,
        width: f64,
    },
    Circle {
        at: [f64; 2],
        r: f64,
        fill: Color,
    },
    Text {
        at: [f64; 2],
        text: String,
        /// Glyph height in pixels (a multiple of 8 renders crisply in the PNG).
        size: u32,
        color: Color,
        anchor: Anchor,
        vertical: bool,
    },
}

/// A figure of `width` × `height` pixels on a white background.
#[derive(Clone, Debug)]
pub struct Figure {
    pub width: u32,
    pub height: u32,
    items: Vec<Item>,
}

impl Figure {
    pub fn new(width: u32, height: u32) -> Figure {
        Figure {
            width,
            height,
            items: vec![],
        }
    }

    pub fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, fill: Color, stroke: Option<Color>) {
        self.items.push(Item::Rect {
            x,
            y,
            w,
            h,
            fill,
            stroke,
        });
    }

    pub fn line(&mut self, from: [f64; 2], to: [f64; 2], color: Color, width: f64) {
        self.items.push(Item::Line {
            from,
            to,
            color,
            width,
        });
    }

    pub fn circle(&mut self, at: [f64; 2], r: f64, fill: Color) {
        self.items.push(Item::Circle { at, r, fill });
    }

    pub fn text(&mut self, at: [f64; 2], text: &str, size: u32, anchor: Anchor) {
        self.text_in(at, text, size, anchor, BLACK, false);
    }

    pub fn text_in(
        &mut self,
        at: [f64; 2],
        text: &str,
        size: u32,
        anchor: Anchor,
        color: Color,
        vertical: bool,
    ) {
        self.items.push(Item::Text {
            at,
            text: text.to_string(),
            size,
            color,
            anchor,
            vertical,
        });
    }

    /// Text width in pixels at `size` (8 × 8 glyphs scaled).
    pub fn text_width(text: &str, size: u32) -> f64 {
        (text.chars().count() as u32 * size) as f64
    }

    pub fn to_svg(&self) -> String {
        let hex = |c: Color| format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2]);
        let mut s = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"DejaVu Sans Mono, monospace\">\n<rect width=\"{w}\" height=\"{h}\" fill=\"#ffffff\"/>\n",
            w = self.width,
            h = self.height
        );
        for item in &self.items {
            match item {
                Item::Rect {
                    x,
                    y,
                    w,
                    h,
                    fill,
                    stroke,
                } => {
                    let stroke = stroke.map_or(String::new(), |c| {
                        format!(" stroke=\"{}\" stroke-width=\"1\"", hex(c))
                    });
                    let _ = writeln!(
                        s,
                        "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{w:.1}\" height=\"{h:.1}\" fill=\"{}\"{stroke}/>",
                        hex(*fill)
                    );
                }
                Item::Line {
                    from,
                    to,
                    color,
                    width,
                } => {
                    let _ = writeln!(
                        s,
                        "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"{}\" stroke-width=\"{width:.1}\"/>",
                        from[0],
                        from[1],
                        to[0],
                        to[1],
                        hex(*color)
                    );
                }
                Item::Circle { at, r, fill } => {
                    let _ = writeln!(
                        s,
                        "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"{r:.1}\" fill=\"{}\"/>",
                        at[0],
                        at[1],
                        hex(*fill)
                    );
                }
                Item::Text {
                    at,
                    text,
                    size,
                    color,
                    anchor,
                    vertical,
                } => {
                    let anchor = match anchor {
                        Anchor::Start => "start",
                        Anchor::Middle => "middle",
                        Anchor::End => "end",
                    };
                    let rotate = if *vertical {
                        format!(" transform=\"rotate(-90 {:.1} {:.1})\"", at[0], at[1])
                    } else {
                        String::new()
                    };
                    let escaped = text
                        .replace('&', "&amp;")
                        .replace('<', "&lt;")
                        .replace('>', "&gt;");
                    // The PNG's glyphs sit above the anchor's baseline; SVG text does too.
                    let _ = writeln!(
                        s,
                        "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"{size}\" fill=\"{}\" text-anchor=\"{anchor}\"{rotate}>{escaped}</text>",
                        at[0],
                        at[1],
                        hex(*color)
                    );
                }
            }
        }
        s + "</svg>\n"
    }

    pub fn to_png(&self) -> RgbImage {
        let mut img = RgbImage::from_pixel(self.width, self.height, Rgb(WHITE));
        let (w, h) = (self.width as i64, self.height as i64);
        let put = |img: &mut RgbImage, x: i64, y: i64, c: Color| {
            if x >= 0 && y >= 0 && x < w && y < h {
                img.put_pixel(x as u32, y as u32, Rgb(c));
            }
        };
        for item in &self.items {
            match item {
                Item::Rect {
                    x,
                    y,
                    w: rw,
                    h: rh,
                    fill,
                    stroke,
                } => {
                    let (x0, y0) = (x.round() as i64, y.round() as i64);
                    let (x1, y1) = ((x + rw).round() as i64, (y + rh).round() as i64);
                    for py in y0..y1 {
                        for px in x0..x1 {
                            let edge = px == x0 || px == x1 - 1 || py == y0 || py == y1 - 1;
                            let c = match stroke {
                                Some(s) if edge => *s,
                                _ => *fill,
                            };
                            put(&mut img, px, py, c);
                        }
                    }
                }
                Item::Line {
                    from,
                    to,
                    color,
                    width,
                } => {
                    let steps = (to[0] - from[0]).abs().max((to[1] - from[1]).abs()).ceil() as i64;
                    let half = ((width - 1.0) / 2.0).max(0.0).round() as i64;
                    for k in 0..=steps.max(1) {
                        let t = k as f64 / steps.max(1) as f64;
                        let x = (from[0] + t * (to[0] - from[0])).round() as i64;
                        let y = (from[1] + t * (to[1] - from[1])).round() as i64;
                        for dy in -half..=half {
                            for dx in -half..=half {
                                put(&mut img, x + dx, y + dy, *color);
                            }
                        }
                    }
                }
                Item::Circle { at, r, fill } => {
                    let ri = r.ceil() as i64;
                    let (cx, cy) = (at[0].round() as i64, at[1].round() as i64);
                    for dy in -ri..=ri {
                        for dx in -ri..=ri {
                            if ((dx * dx + dy * dy) as f64) <= r * r {
                                put(&mut img, cx + dx, cy + dy, *fill);
                            }
                        }
                    }
                }
                Item::Text {
                    at,
                    text,
                    size,
                    color,
                    anchor,
                    vertical,
                } => {
                    let scale = (*size / 8).max(1) as i64;
                    let len = text.chars().count() as i64 * 8 * scale;
                    let shift = match anchor {
                        Anchor::Start => 0,
                        Anchor::Middle => len / 2,
                        Anchor::End => len,
                    };
                    let (ax, ay) = (at[0].round() as i64, at[1].round() as i64);
                    for (i, ch) in text.chars().enumerate() {
                        let code = if ch.is_ascii() {
                            ch as usize
                        } else {
                            b'?' as usize
                        };
                        let glyph = font8x8::legacy::BASIC_LEGACY[code];
                        for (row, bits) in glyph.iter().enumerate() {
                            for col in 0..8 {
                                if bits & (1 << col) == 0 {
                                    continue;
                                }
                                for sy in 0..scale {
                                    for sx in 0..scale {
                                        // Along the text u, across it v (up from the baseline).
                                        let u = i as i64 * 8 * scale + col * scale + sx - shift;
                                        let v = (8 - row as i64) * scale - sy;
                                        let (x, y) = if *vertical {
                                            (ax - v, ay - u)
                                        } else {
                                            (ax + u, ay - v)
                                        };
                                        put(&mut img, x, y, *color);
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        img
    }

    /// Writes `<stem>.png` and `<stem>.svg` atomically; returns both paths.
    pub fn save(&self, stem: &Path) -> Result<[PathBuf; 2]> {
        let png = stem.with_extension("png");
        let svg = stem.with_extension("svg");
        let img = self.to_png();
        write_atomic_with(&png, |w| {
            img.write_to(w, image::ImageFormat::Png)
                .map_err(std::io::Error::other)
        })?;
        write_atomic(&svg, self.to_svg().as_bytes())?;
        Ok([png, svg])
    }
}
