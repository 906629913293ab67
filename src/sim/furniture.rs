//! Street furniture: the small, dense objects along a pavement (signs, bins, rows of
//! bollards, benches, bus shelters) that make one street corner differ from the next.

use super::style::Furniture;
use super::world::{Material, Object, Shape};
use rand::Rng;

/// The objects of one piece of furniture of `kind` at `c` on ground level `z`, its long side
/// along `yaw` (the street's direction).
pub fn furniture(
    kind: Furniture,
    c: [f32; 2],
    z: f32,
    yaw: f32,
    rng: &mut impl Rng,
) -> Vec<Object> {
    let along = [yaw.cos(), yaw.sin()];
    let post = |x: f32, y: f32, radius: f32, h: f32| {
        Object::solid(
            Shape::Cylinder {
                x,
                y,
                radius,
                z0: z - 0.3,
                z1: z + h,
            },
            Material::METAL,
        )
    };
    match kind {
        Furniture::Sign => {
            let h = rng.gen_range(2.2..3.2);
            vec![
                post(c[0], c[1], 0.04, h),
                Object::solid(
                    Shape::cuboid([c[0], c[1], z + h - 0.3], [0.35, 0.03, 0.35], yaw + 1.3),
                    Material::METAL,
                ),
            ]
        }
        Furniture::Bin => vec![post(c[0], c[1], 0.3, 1.0)],
        Furniture::Bollards => {
            let count = rng.gen_range(3..8);
            (0..count)
                .map(|k| {
                    let u = (k as f32 - count as f32 * 0.5) * 1.5;
                    post(c[0] + along[0] * u, c[1] + along[1] * u, 0.1, 0.9)
                })
                .collect()
        }
        Furniture::Bench => vec![Object::solid(
            Shape::cuboid([c[0], c[1], z + 0.45], [0.9, 0.3, 0.45], yaw),
            Material::CONCRETE,
        )],
        Furniture::Shelter => {
            let mut parts = vec![
                Object::solid(
                    Shape::cuboid([c[0], c[1], z + 2.5], [1.8, 0.8, 0.06], yaw),
                    Material::METAL,
                ),
                Object::porous(
                    Shape::cuboid([c[0], c[1], z + 1.2], [1.8, 0.03, 1.2], yaw),
                    Material::GLASS,
                    0.5,
                ),
            ];
            for s in [-1.0f32, 1.0] {
                parts.push(post(
                    c[0] + along[0] * 1.75 * s,
                    c[1] + along[1] * 1.75 * s,
                    0.05,
                    2.5,
                ));
            }
            parts
        }
    }
}
