//! Trees, hedges and bushes: what foliage a town has, and how it looks on a date.
//!
//! Real crowns are irregular and partly see-through, and in winter many trees are bare; with
//! the vegetation mechanism on, a crown is a cluster of lobes whose porosity follows the
//! season, and gardens and embankments have hedges and bushes. Without it a crown is one
//! ellipsoid.

use super::world::{Material, Object, Shape};
use rand::Rng;

/// A tree: trunk, and a crown of one or more lobes (offsets and radii relative to `crown`).
#[derive(Clone, Debug)]
pub struct Tree {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub trunk: f32,
    pub crown: f32,
    pub lobes: Vec<([f32; 3], f32)>,
}

/// How foliage looks on a date.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Foliage {
    /// Crown size relative to summer.
    pub size: f32,
    /// Probability that a beam passes through a crown.
    pub porosity: f32,
}

impl Tree {
    /// A tree at (x, y, z); irregular (several lobes) when `irregular`.
    pub fn new(
        [x, y, z]: [f32; 3],
        trunk: f32,
        crown: f32,
        irregular: bool,
        rng: &mut impl Rng,
    ) -> Tree {
        let mut lobes = vec![([0.0, 0.0, 0.0], 1.0)];
        if irregular {
            lobes[0].1 = rng.gen_range(0.7..0.9);
            for _ in 0..rng.gen_range(2..5) {
                let a = rng.gen_range(0.0..std::f32::consts::TAU);
                let r = rng.gen_range(0.3..0.6);
                lobes.push((
                    [a.cos() * r, a.sin() * r, rng.gen_range(-0.3..0.4)],
                    rng.gen_range(0.45..0.75),
                ));
            }
        }
        Tree {
            x,
            y,
            z,
            trunk,
            crown,
            lobes,
        }
    }

    /// The trunk and crown lobes as objects, with `foliage` and a per-date size factor `jitter`.
    pub fn objects(&self, foliage: Foliage, jitter: f32) -> Vec<Object> {
        let crown = self.crown * foliage.size * jitter;
        let top = self.z + self.trunk + crown;
        let mut out = vec![Object::solid(
            Shape::Cylinder {
                x: self.x,
                y: self.y,
                radius: 0.18,
                z0: self.z - 0.5,
                z1: top,
            },
            Material::VEGETATION,
        )];
        for &(o, r) in &self.lobes {
            let radius = crown * r;
            out.push(Object::porous(
                Shape::Ellipsoid {
                    center: [
                        self.x + o[0] * self.crown,
                        self.y + o[1] * self.crown,
                        top + o[2] * self.crown,
                    ],
                    radii: [radius, radius, radius * 1.2],
                },
                Material::VEGETATION,
                foliage.porosity,
            ));
        }
        out
    }
}

/// A hedge of `length` along direction `yaw` centred at `c` (ground level `z`).
pub fn hedge(c: [f32; 2], z: f32, length: f32, yaw: f32, rng: &mut impl Rng) -> Object {
    let h = rng.gen_range(0.8..1.8);
    Object::porous(
        Shape::cuboid(
            [c[0], c[1], z + h * 0.5 - 0.2],
            [length * 0.5, rng.gen_range(0.35..0.6), h * 0.5 + 0.2],
            yaw,
        ),
        Material::VEGETATION,
        0.35,
    )
}

/// A bush at `c` (ground level `z`).
pub fn bush(c: [f32; 2], z: f32, rng: &mut impl Rng) -> Object {
    let r = rng.gen_range(0.5..1.3);
    Object::porous(
        Shape::Ellipsoid {
            center: [c[0], c[1], z + r * 0.6],
            radii: [r, r * rng.gen_range(0.7..1.3), r * 0.8],
        },
        Material::VEGETATION,
        0.3,
    )
}
