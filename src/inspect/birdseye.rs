//! `ccl data show`: bird's-eye images of clouds, coloured by height (each cloud's own 2nd to
//! 98th height percentile spans the ramp).

use crate::data::environment::Environment;
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use image::{Rgb, RgbImage};
use std::path::Path;

const TILE: u32 = 256;

/// Colour ramp from low (blue) through green to high (red) for t in [0, 1].
fn ramp(t: f32) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0);
    let (r, g, b) = if t < 0.5 {
        (0.0, t * 2.0, 1.0 - t * 2.0)
    } else {
        ((t - 0.5) * 2.0, 1.0 - (t - 0.5) * 2.0, 0.0)
    };
    Rgb([(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8])
}

/// Draws one cloud (normalised into [−1, 1]) into a tile at `(ox, oy)`, x to the right and y up.
fn draw(img: &mut RgbImage, cloud: &[[f32; 3]], ox: u32, oy: u32) {
    let mut z: Vec<f32> = cloud.iter().map(|p| p[2]).collect();
    z.sort_by(f32::total_cmp);
    let (lo, hi) = match z.len() {
        0 => (0.0, 1.0),
        n => (z[n / 50], z[n - 1 - n / 50].max(z[n / 50] + 1e-6)),
    };
    for p in cloud {
        let px = ((p[0] + 1.0) * 0.5 * (TILE - 1) as f32).round();
        let py = ((1.0 - (p[1] + 1.0) * 0.5) * (TILE - 1) as f32).round();
        if (0.0..TILE as f32).contains(&px) && (0.0..TILE as f32).contains(&py) {
            img.put_pixel(
                ox + px as u32,
                oy + py as u32,
                ramp((p[2] - lo) / (hi - lo)),
            );
        }
    }
}

fn encode(img: &RgbImage) -> Vec<u8> {
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .expect("PNG encoding into memory");
    bytes.into_inner()
}

/// Writes `<env>.png` (a strip of `per_env` test clouds from different places) for every
/// environment, and `overview.png` with all strips stacked in protocol order.
pub fn write_birdseye(
    dir: &Path,
    envs: &[Environment],
    per_env: usize,
) -> Result<Vec<std::path::PathBuf>> {
    if per_env == 0 {
        return Err(Error::Invalid(
            "--per-environment must be at least 1".into(),
        ));
    }
    let mut overview = RgbImage::from_pixel(
        TILE * per_env as u32,
        TILE * envs.len() as u32,
        Rgb([16, 16, 16]),
    );
    let mut written = vec![];
    for (row, env) in envs.iter().enumerate() {
        let set = if env.test.is_empty() {
            &env.training
        } else {
            &env.test
        };
        let mut strip = RgbImage::from_pixel(TILE * per_env as u32, TILE, Rgb([16, 16, 16]));
        let n = set.clouds.len();
        for k in 0..per_env.min(n) {
            // Golden-ratio steps spread the picks over runs and over places within a run.
            let i = (((k as f64 * 0.618_034 + 0.1).fract()) * n as f64) as usize;
            draw(&mut strip, &set.clouds[i], k as u32 * TILE, 0);
            draw(
                &mut overview,
                &set.clouds[i],
                k as u32 * TILE,
                row as u32 * TILE,
            );
        }
        let path = dir.join(format!("{}.png", env.spec.name));
        write_atomic(&path, &encode(&strip))?;
        written.push(path);
    }
    let path = dir.join("overview.png");
    write_atomic(&path, &encode(&overview))?;
    written.push(path);
    Ok(written)
}
