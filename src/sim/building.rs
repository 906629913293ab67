//! Buildings: their types, their volumes and the relief of their street facades.
//!
//! A [`Template`] is a building type: footprint, height, form, material and facade. With
//! aliasing on, a town draws a few templates and repeats them (whole terraced rows of one
//! house type in Oxford, towers of a few designs in DCC); otherwise every building draws its
//! own. [`Template::build`] places one at a plot; with facade relief on, its walls get
//! recessed windows and its street front bay windows, balconies and awnings.

use super::style::Style;
use super::world::{Facade, Material, Object, Shape};
use rand::Rng;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Form {
    Plain,
    /// A front wing plus a wing running back from one end.
    LShaped,
    /// A low podium with a slimmer tower set back on top of it.
    Podium,
}

/// A building type.
#[derive(Clone, Debug)]
pub struct Template {
    pub frontage: f32,
    pub depth: f32,
    pub height: f32,
    pub form: Form,
    pub material: Material,
    pub storey: f32,
    pub pitch: f32,
    pub window_width: f32,
    pub window_height: f32,
    pub shop_front: bool,
    pub bay: bool,
    pub balconies: bool,
    pub awning: bool,
    /// Where along the front the bay window stands (fraction of the frontage).
    pub bay_at: f32,
    /// A second wing's height relative to the main one (L-shaped forms).
    pub wing: f32,
}

/// Where a building stands: the centre of its footprint, the street's direction, and which
/// side of the street it is on (`normal` points from the street to the building times `side`).
#[derive(Clone, Copy, Debug)]
pub struct Plot {
    pub centre: [f32; 2],
    pub yaw: f32,
    pub side: f32,
    pub normal: [f32; 2],
    /// Ground level under the building.
    pub ground: f32,
}

impl Template {
    pub fn draw(s: &Style, rng: &mut impl Rng) -> Template {
        let r: f32 = rng.gen();
        let form = if r < s.podium {
            Form::Podium
        } else if r < s.podium + s.l_shaped {
            Form::LShaped
        } else {
            Form::Plain
        };
        let material = if rng.gen::<f32>() < s.glass {
            Material::GLASS
        } else {
            Material::BUILDING
        };
        let pitch = rng.gen_range(s.window_pitch.clone());
        let storey = rng.gen_range(s.storey.clone());
        Template {
            frontage: rng.gen_range(s.frontage.clone()),
            depth: rng.gen_range(s.depth.clone()),
            height: rng.gen_range(s.height.clone()),
            form,
            material,
            storey,
            pitch,
            window_width: pitch * rng.gen_range(0.35..0.7),
            window_height: storey * rng.gen_range(0.35..0.55),
            shop_front: rng.gen::<f32>() < s.shop_fronts,
            bay: rng.gen::<f32>() < s.bays,
            balconies: rng.gen::<f32>() < s.balconies,
            awning: rng.gen::<f32>() < s.awnings,
            bay_at: rng.gen_range(0.2..0.8),
            wing: rng.gen_range(0.6..1.0),
        }
    }

    /// One house of a terrace of this type: its own width and height (an old street's
    /// roofline varies house by house), and now and then a bay window more or less.
    pub fn house(&self, s: &Style, rng: &mut impl Rng) -> Template {
        let mut t = self.clone();
        t.frontage = rng.gen_range(s.frontage.clone());
        t.height = rng.gen_range(s.height.clone());
        if rng.gen::<f32>() < 0.25 {
            t.bay = !t.bay;
        }
        t
    }

    /// The volumes (and, with `relief`, the facade details) of this building at `plot`, with
    /// its frontage and depth clipped to `frontage` and `depth`.
    pub fn build(&self, plot: &Plot, frontage: f32, depth: f32, relief: bool) -> Vec<Object> {
        let [cx, cy] = plot.centre;
        let (yaw, side, n) = (plot.yaw, plot.side, plot.normal);
        let z = plot.ground - 1.0;
        let height = self.height;
        let facade = relief.then_some(Facade {
            base: plot.ground,
            storey: self.storey,
            sill: self.storey * 0.3,
            window_height: self.window_height,
            pitch: self.pitch,
            window_width: self.window_width,
            phase: 0.0,
            recess: 0.25,
            shop_front: self.shop_front,
        });
        let block = |cx: f32, cy: f32, hx: f32, hy: f32, h: f32| Object {
            facade,
            ..Object::solid(
                Shape::cuboid([cx, cy, z + h * 0.5], [hx, hy, h * 0.5], yaw),
                self.material,
            )
        };
        let mut parts = vec![];
        match self.form {
            Form::Podium => {
                let podium = (self.storey * 1.6).min(height * 0.5);
                parts.push(block(cx, cy, frontage * 0.5, depth * 0.5, podium + 1.0));
                parts.push(block(
                    cx + n[0] * side * depth * 0.1,
                    cy + n[1] * side * depth * 0.1,
                    frontage * 0.32,
                    depth * 0.32,
                    height + 1.0,
                ));
            }
            Form::LShaped => {
                parts.push(block(cx, cy, frontage * 0.5, depth * 0.25, height + 1.0));
                let back = [
                    cx + n[0] * side * depth * 0.25,
                    cy + n[1] * side * depth * 0.25,
                ];
                let shift = frontage * 0.3;
                parts.push(block(
                    back[0] - yaw.cos() * shift,
                    back[1] - yaw.sin() * shift,
                    frontage * 0.2,
                    depth * 0.5,
                    height * self.wing + 1.0,
                ));
            }
            Form::Plain => parts.push(block(cx, cy, frontage * 0.5, depth * 0.5, height + 1.0)),
        }
        if relief {
            let front_depth = match self.form {
                Form::LShaped => depth * 0.5,
                _ => depth,
            };
            parts.extend(self.relief(plot, frontage, front_depth));
        }
        parts
    }

    /// Bay windows, balconies and an awning on the street front.
    fn relief(&self, plot: &Plot, frontage: f32, depth: f32) -> Vec<Object> {
        let (yaw, side, n) = (plot.yaw, plot.side, plot.normal);
        let out = [-n[0] * side, -n[1] * side];
        let along = [yaw.cos(), yaw.sin()];
        // A point `u` along the front (0 = centre), `d` in front of the wall, at height `z`.
        let at = |u: f32, d: f32, z: f32| {
            [
                plot.centre[0] + along[0] * u + out[0] * (depth * 0.5 + d),
                plot.centre[1] + along[1] * u + out[1] * (depth * 0.5 + d),
                plot.ground + z,
            ]
        };
        let storeys = ((self.height / self.storey).floor() as usize).max(1);
        let mut parts = vec![];
        if self.bay {
            let w = (frontage * 0.35).clamp(1.6, 3.0);
            let u = (self.bay_at - 0.5) * (frontage - w);
            let h = self.storey * storeys.min(2) as f32 - 0.4;
            parts.push(Object::solid(
                Shape::cuboid(at(u, 0.35, 0.3 + h * 0.5), [w * 0.5, 0.35, h * 0.5], yaw),
                self.material,
            ));
        }
        if self.balconies {
            let step = self.pitch * 2.0;
            let count = ((frontage / step).floor() as usize).max(1);
            for level in 1..storeys {
                for k in 0..count {
                    let u = (k as f32 + 0.5) * step - count as f32 * step * 0.5;
                    let z = level as f32 * self.storey;
                    parts.push(Object::solid(
                        Shape::cuboid(at(u, 0.6, z), [step * 0.35, 0.6, 0.08], yaw),
                        Material::CONCRETE,
                    ));
                    parts.push(Object::porous(
                        Shape::cuboid(at(u, 1.15, z + 0.55), [step * 0.35, 0.04, 0.5], yaw),
                        Material::METAL,
                        0.5,
                    ));
                }
            }
        }
        if self.awning {
            parts.push(Object::solid(
                Shape::cuboid(at(0.0, 0.7, 2.7), [frontage * 0.4, 0.7, 0.06], yaw),
                Material::FABRIC,
            ));
        }
        parts
    }
}
