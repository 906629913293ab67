//! Procedural towns: the static layout of an environment and its look on a given date.
//!
//! A [`Town`] holds what stays put: streets, buildings (from [`super::building`]), walls,
//! fences and hedges, trees, poles and street furniture, parking slots. [`Town::world_on`]
//! adds what changes between traversals (parked cars, foliage, rebuilt buildings,
//! scaffolding, roadworks) and returns a ray-castable [`World`]. Which details exist at all is
//! up to the [`Realism`] switches.

use super::building::{Plot, Template};
use super::date::Date;
use super::furniture::furniture;
use super::realism::{Mechanism, Realism};
use super::roads::{dist, RoadGraph};
pub use super::style::TownKind;
use super::style::{Furniture, Style};
use super::vegetation::{bush, hedge, Tree};
use super::world::{Ground, Material, Object, River, Shape, World};
use crate::rng::{label, stream};
use rand::Rng;

#[derive(Clone, Debug)]
struct ParkingSlot {
    x: f32,
    y: f32,
    z: f32,
    yaw: f32,
    /// The car that usually parks here (the seed of its size and place in the slot), if any.
    resident: Option<u64>,
}

/// A building's street front, where scaffolding goes up on a construction date.
#[derive(Clone, Debug)]
struct Front {
    /// Centre of the front wall at ground level.
    centre: [f32; 3],
    yaw: f32,
    /// Unit vector from the wall towards the street.
    out: [f32; 2],
    width: f32,
    height: f32,
}

/// A kerb-side lane where roadworks can close a stretch.
#[derive(Clone, Debug)]
struct Lane {
    start: [f32; 3],
    yaw: f32,
    length: f32,
}

/// The static layout of a town.
pub struct Town {
    pub kind: TownKind,
    pub graph: RoadGraph,
    pub ground: Ground,
    pub extent: [f32; 2],
    pub road_half_width: f32,
    buildings: Vec<Vec<Object>>,
    fronts: Vec<Front>,
    fixed: Vec<Object>,
    trees: Vec<Tree>,
    parking: Vec<ParkingSlot>,
    lanes: Vec<Lane>,
}

impl Town {
    /// Generates a town of `kind` covering about `size` metres square.
    pub fn generate(kind: TownKind, size: [f32; 2], seed: u64, realism: &Realism) -> Town {
        let style = kind.style();
        let mut rng = stream(seed, &[label("town")]);
        let amp = style.hill_amplitude;
        let waves = (0..3)
            .map(|i| {
                let wl: f32 = rng.gen_range(250.0..700.0) * (1.0 + i as f32 * 0.5);
                let ang: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
                let k = std::f32::consts::TAU / wl;
                (
                    amp / (1.0 + i as f32),
                    k * ang.cos(),
                    k * ang.sin(),
                    rng.gen_range(0.0..std::f32::consts::TAU),
                )
            })
            .collect();
        let mut ground = Ground { waves, river: None };
        let margin = 60.0;
        let graph = if kind == TownKind::Riverside {
            let river = River {
                a: size[1] * 0.5,
                b: 0.0,
                c: 25.0,
                wavelength: 180.0,
                half_width: 28.0,
                bank: 12.0,
                depth: 3.0,
            };
            let graph = riverside_roads(&river, size, margin, style.road_half_width);
            ground.river = Some(river);
            graph
        } else if style.rotated {
            // A grid over the whole diagonal, turned to a random angle and clipped to the map.
            let diagonal = (size[0] * size[0] + size[1] * size[1]).sqrt();
            let n = (diagonal / style.block).ceil() as usize + 1;
            let span = (n - 1) as f32 * style.block;
            let origin = [(size[0] - span) * 0.5, (size[1] - span) * 0.5];
            let angle = rng.gen_range(0.0..std::f32::consts::FRAC_PI_2);
            let turned = RoadGraph::grid(
                n,
                n,
                style.block,
                origin,
                style.jitter,
                style.drop_edges,
                &mut rng,
            )
            .rotated_within(angle, size, margin);
            // A map too small for a turned grid (the smoke preset) keeps the map's axes.
            if turned.nodes.len() >= 9 {
                turned
            } else {
                axis_grid(&style, size, margin, &mut rng)
            }
        } else {
            axis_grid(&style, size, margin, &mut rng)
        };
        let mut town = Town {
            kind,
            graph,
            ground,
            extent: size,
            road_half_width: style.road_half_width,
            buildings: vec![],
            fronts: vec![],
            fixed: vec![],
            trees: vec![],
            parking: vec![],
            lanes: vec![],
        };
        town.furnish(&style, realism, &mut rng);
        town
    }

    /// Height at which the vehicle drives at (x, y): terrain, or a bridge deck over water.
    pub fn road_height(&self, x: f32, y: f32) -> f32 {
        let (h, _) = self.ground.height(x, y);
        let base: f32 = self
            .ground
            .waves
            .iter()
            .map(|&(a, kx, ky, p)| a * (kx * x + ky * y + p).sin())
            .sum();
        h.max(base)
    }

    fn is_clear(&self, x: f32, y: f32) -> bool {
        x > 1.0
            && y > 1.0
            && x < self.extent[0] - 1.0
            && y < self.extent[1] - 1.0
            && !self.ground.height(x, y).1
            && self
                .ground
                .river
                .as_ref()
                .is_none_or(|r| r.offset(x, y).abs() > r.half_width + r.bank + 2.0)
    }

    fn river_distance(&self, p: [f32; 2]) -> f32 {
        self.ground
            .river
            .as_ref()
            .map_or(f32::INFINITY, |r| r.offset(p[0], p[1]).abs())
    }

    fn near_river(&self, x: f32, y: f32) -> bool {
        self.ground
            .river
            .as_ref()
            .is_some_and(|r| r.offset(x, y).abs() < r.half_width + r.bank + 40.0)
    }

    fn furnish(&mut self, s: &Style, realism: &Realism, rng: &mut impl Rng) {
        let aliasing = realism.on(Mechanism::Aliasing);
        let relief = realism.on(Mechanism::FacadeRelief);
        let vegetation = realism.on(Mechanism::Vegetation);
        let catalogue: Vec<Template> = (0..s.templates).map(|_| Template::draw(s, rng)).collect();
        // Riverside's banks: one kind of tree, planted in regular rows, when aliasing is on.
        let bank_crown = rng.gen_range(s.crown.clone());
        let edges = self.graph.edges.clone();
        for &(a, b) in &edges {
            let (pa, pb) = (self.graph.nodes[a], self.graph.nodes[b]);
            let len = dist(pa, pb);
            let u = [(pb[0] - pa[0]) / len, (pb[1] - pa[1]) / len];
            let n = [-u[1], u[0]];
            let yaw = u[1].atan2(u[0]);
            let rw = s.road_half_width;
            let at = |along: f32, side: f32, off: f32| {
                [
                    pa[0] + u[0] * along + n[0] * side * off,
                    pa[1] + u[1] * along + n[1] * side * off,
                ]
            };
            let bridge = self.ground.river.as_ref().is_some_and(|r| {
                r.offset(pa[0], pa[1]).signum() != r.offset(pb[0], pb[1]).signum()
            });
            if bridge {
                self.add_bridge(pa, pb, yaw, len, rw);
                continue;
            }
            let end_margin = rw + 6.0;
            for side in [-1.0f32, 1.0] {
                // Buildings along the block front. With aliasing, a street side has one
                // setback and rhythm: a terrace is one house type wall to wall (its roofline
                // still varies house by house), detached buildings repeat the town's types.
                let row = (aliasing && s.terraced)
                    .then(|| catalogue[rng.gen_range(0..catalogue.len())].clone());
                let row_setback = rng.gen_range(s.setback.clone());
                let row_gap = rng.gen_range(s.gap.clone());
                let mut along = end_margin + rng.gen_range(0.0..4.0);
                while along < len - end_margin {
                    let template = match &row {
                        Some(t) => t.house(s, rng),
                        None if aliasing && !catalogue.is_empty() => {
                            catalogue[rng.gen_range(0..catalogue.len())].clone()
                        }
                        None => Template::draw(s, rng),
                    };
                    let front = template.frontage.min(len - end_margin - along);
                    if front < 4.0 {
                        break;
                    }
                    let max_depth = (s.block * 0.5 - rw - s.setback.end() - 2.0).max(6.0);
                    let depth = template.depth.min(max_depth);
                    let setback = if aliasing {
                        row_setback
                    } else {
                        rng.gen_range(s.setback.clone())
                    };
                    let c = at(along + front * 0.5, side, rw + 2.0 + setback + depth * 0.5);
                    let fill = if row.is_some() { 1.0 } else { s.fill };
                    let place = rng.gen::<f32>() < fill && self.is_clear(c[0], c[1]);
                    if place {
                        let ground = self.ground.height(c[0], c[1]).0;
                        let plot = Plot {
                            centre: c,
                            yaw,
                            side,
                            normal: n,
                            ground,
                        };
                        self.buildings
                            .push(template.build(&plot, front, depth, relief));
                        let out = [-n[0] * side, -n[1] * side];
                        self.fronts.push(Front {
                            centre: [
                                c[0] + out[0] * depth * 0.5,
                                c[1] + out[1] * depth * 0.5,
                                ground,
                            ],
                            yaw,
                            out,
                            width: front,
                            height: template.height,
                        });
                    }
                    let gap = match (&row, aliasing) {
                        (Some(_), _) => 0.0,
                        (None, true) => row_gap,
                        (None, false) => rng.gen_range(s.gap.clone()),
                    };
                    along += front + gap;
                }
                // Walls, fences or hedges at the front of the plots. With aliasing, a road
                // along Riverside's bank has the same railing all the way on its river side.
                let mid = at(len * 0.5, side, rw);
                let bank_row = aliasing && self.near_river(mid[0], mid[1]);
                let river_side = bank_row && {
                    let (inner, outer) = (at(len * 0.5, side, 0.0), at(len * 0.5, side, rw + 10.0));
                    self.river_distance(outer) < self.river_distance(inner)
                };
                let wall = !river_side && rng.gen::<f32>() < s.wall_probability;
                let fence = river_side || !wall && rng.gen::<f32>() < s.fence_probability;
                let hedges =
                    !wall && !fence && vegetation && rng.gen::<f32>() < s.hedge_probability;
                if wall || fence || hedges {
                    let off = rw + 1.2 + rng.gen_range(0.0..1.0);
                    let mut along = end_margin;
                    while along < len - end_margin {
                        let seg = if river_side {
                            10.0f32
                        } else {
                            rng.gen_range(6.0..16.0f32)
                        }
                        .min(len - end_margin - along);
                        let c = at(along + seg * 0.5, side, off);
                        if self.is_clear(c[0], c[1]) {
                            let z = self.ground.height(c[0], c[1]).0;
                            if hedges {
                                self.fixed.push(hedge(c, z, seg, yaw, rng));
                            } else {
                                let (h, material, porosity) = if wall {
                                    (rng.gen_range(1.2..2.6), Material::CONCRETE, 0.0)
                                } else {
                                    (rng.gen_range(1.0..1.6), Material::METAL, 0.55)
                                };
                                self.fixed.push(Object::porous(
                                    Shape::cuboid(
                                        [c[0], c[1], z + h * 0.5 - 0.3],
                                        [seg * 0.5, 0.15, h * 0.5 + 0.3],
                                        yaw,
                                    ),
                                    material,
                                    porosity,
                                ));
                            }
                        }
                        along += seg
                            + if river_side {
                                0.3
                            } else {
                                rng.gen_range(0.5..4.0)
                            };
                    }
                }
                // Street trees: along Riverside's banks, with aliasing, rows of one kind.
                let (spacing, probability, spread) = if bank_row {
                    (9.0, 0.85, 0.15)
                } else {
                    (s.tree_spacing, s.tree_probability, 0.3)
                };
                if spacing > 0.0 {
                    let mut along = end_margin * 0.5 + rng.gen_range(0.0..spacing);
                    while along < len - end_margin * 0.5 {
                        let c = at(along, side, rw + 1.0 + rng.gen_range(0.0..0.6));
                        if rng.gen::<f32>() < probability && self.is_clear(c[0], c[1]) {
                            let z = self.ground.height(c[0], c[1]).0;
                            let (trunk, crown) = if bank_row {
                                (
                                    2.6 + rng.gen_range(-0.3..0.3),
                                    bank_crown * rng.gen_range(0.75..1.25),
                                )
                            } else {
                                (rng.gen_range(1.8..3.5), rng.gen_range(s.crown.clone()))
                            };
                            self.trees.push(Tree::new(
                                [c[0], c[1], z],
                                trunk,
                                crown,
                                vegetation,
                                rng,
                            ));
                        }
                        along += spacing * rng.gen_range(1.0 - spread..1.0 + spread);
                    }
                }
                if vegetation && s.bush_spacing > 0.0 {
                    let mut along = end_margin + rng.gen_range(0.0..s.bush_spacing);
                    while along < len - end_margin {
                        let c = at(along, side, rw + 2.5 + rng.gen_range(0.0..2.5));
                        if self.is_clear(c[0], c[1]) {
                            let z = self.ground.height(c[0], c[1]).0;
                            self.fixed.push(bush(c, z, rng));
                        }
                        along += s.bush_spacing * rng.gen_range(0.5..1.5);
                    }
                }
                if s.pole_spacing > 0.0 {
                    let mut along = end_margin * 0.5 + rng.gen_range(0.0..s.pole_spacing);
                    while along < len - end_margin * 0.5 {
                        let c = at(along, side, rw + 0.6);
                        if self.is_clear(c[0], c[1]) {
                            let z = self.ground.height(c[0], c[1]).0;
                            let h = rng.gen_range(5.0..9.0);
                            self.fixed.push(Object::solid(
                                Shape::Cylinder {
                                    x: c[0],
                                    y: c[1],
                                    radius: 0.13,
                                    z0: z - 0.5,
                                    z1: z + h,
                                },
                                Material::METAL,
                            ));
                        }
                        along += s.pole_spacing * rng.gen_range(0.8..1.2);
                    }
                }
                if realism.on(Mechanism::StreetFurniture) {
                    self.add_furniture(s.furniture, len, end_margin, rw, yaw, &at, side, rng);
                }
                // Parking slots along the kerb.
                let mut along = end_margin;
                while along < len - end_margin - 5.0 {
                    let c = at(along + 2.5, side, rw - 1.1);
                    if self.is_clear(c[0], c[1]) {
                        let resident =
                            (rng.gen::<f32>() < s.parking_probability).then(|| rng.gen());
                        self.parking.push(ParkingSlot {
                            x: c[0],
                            y: c[1],
                            z: self.ground.height(c[0], c[1]).0,
                            yaw,
                            resident,
                        });
                    }
                    along += 6.5;
                }
                let start = at(end_margin, side, rw - 1.4);
                self.lanes.push(Lane {
                    start: [start[0], start[1], self.ground.height(start[0], start[1]).0],
                    yaw,
                    length: (len - 2.0 * end_margin).max(0.0),
                });
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn add_furniture(
        &mut self,
        kinds: &[(Furniture, f32)],
        len: f32,
        end_margin: f32,
        rw: f32,
        yaw: f32,
        at: &impl Fn(f32, f32, f32) -> [f32; 2],
        side: f32,
        rng: &mut impl Rng,
    ) {
        for &(kind, spacing) in kinds {
            let mut along = end_margin * 0.5 + rng.gen_range(0.0..spacing);
            while along < len - end_margin * 0.5 {
                let c = at(along, side, rw + rng.gen_range(0.4..1.4));
                if self.is_clear(c[0], c[1]) {
                    let z = self.ground.height(c[0], c[1]).0;
                    self.fixed.extend(furniture(kind, c, z, yaw, rng));
                }
                along += spacing * rng.gen_range(0.5..1.5);
            }
        }
    }

    fn add_bridge(&mut self, pa: [f32; 2], pb: [f32; 2], yaw: f32, len: f32, rw: f32) {
        let mid = [(pa[0] + pb[0]) * 0.5, (pa[1] + pb[1]) * 0.5];
        let deck_top = self
            .road_height(pa[0], pa[1])
            .max(self.road_height(pb[0], pb[1]));
        let half = [len * 0.5, rw + 1.5, 0.6];
        self.fixed.push(Object::solid(
            Shape::cuboid([mid[0], mid[1], deck_top - 0.6], half, yaw),
            Material::CONCRETE,
        ));
        let n = [-yaw.sin(), yaw.cos()];
        for side in [-1.0f32, 1.0] {
            let off = rw + 1.2;
            self.fixed.push(Object::porous(
                Shape::cuboid(
                    [
                        mid[0] + n[0] * side * off,
                        mid[1] + n[1] * side * off,
                        deck_top + 0.5,
                    ],
                    [len * 0.5, 0.1, 0.5],
                    yaw,
                ),
                Material::METAL,
                0.3,
            ));
        }
        for f in [0.35f32, 0.65] {
            let p = [pa[0] + (pb[0] - pa[0]) * f, pa[1] + (pb[1] - pa[1]) * f];
            self.fixed.push(Object::solid(
                Shape::Cylinder {
                    x: p[0],
                    y: p[1],
                    radius: 1.2,
                    z0: deck_top - 8.0,
                    z1: deck_top - 1.0,
                },
                Material::CONCRETE,
            ));
        }
    }

    /// The ray-castable world as it looks on `date`.
    pub fn world_on(&self, date: &Date) -> World {
        let mut rng = stream(date.seed, &[label("date")]);
        let mut objects = self.fixed.clone();
        for (parts, front) in self.buildings.iter().zip(&self.fronts) {
            if rng.gen::<f32>() < date.rebuilt {
                if rng.gen::<f32>() < 0.4 {
                    continue; // demolished
                }
                let scale = rng.gen_range(0.5..1.6f32);
                for p in parts {
                    let mut p = p.clone();
                    if let Shape::Box { center, half, .. } = &mut p.shape {
                        let base = center[2] - half[2];
                        half[2] *= scale;
                        center[2] = base + half[2];
                    }
                    objects.push(p);
                }
                continue;
            }
            objects.extend(parts.iter().cloned());
            if rng.gen::<f32>() < date.construction {
                objects.push(scaffolding(front));
            }
        }
        for t in &self.trees {
            objects.extend(t.objects(date.foliage, rng.gen_range(0.9..1.1)));
        }
        for p in &self.parking {
            // A slot shows its usual car (or stays empty) with the date's persistence;
            // otherwise whoever happens to park there that day.
            let car_seed = if rng.gen::<f32>() < date.persistence {
                p.resident
            } else {
                let seed: u64 = rng.gen();
                (rng.gen::<f32>() < date.parking).then_some(seed)
            };
            if let Some(seed) = car_seed {
                let mut c_rng = stream(seed, &[label("car")]);
                let shift = c_rng.gen_range(-0.8..0.8f32);
                let (c, s) = (p.yaw.cos(), p.yaw.sin());
                objects.push(car(
                    [p.x + c * shift, p.y + s * shift, p.z],
                    p.yaw + c_rng.gen_range(-0.05..0.05),
                    &mut c_rng,
                ));
            }
        }
        for lane in &self.lanes {
            if lane.length > 12.0 && rng.gen::<f32>() < date.roadworks {
                objects.extend(roadworks(lane, &mut rng));
            }
        }
        World::new(self.ground.clone(), objects, self.extent)
    }
}

/// A street grid along the map's axes, filling it up to `margin` from its edges.
fn axis_grid(style: &Style, size: [f32; 2], margin: f32, rng: &mut impl Rng) -> RoadGraph {
    let cols = ((size[0] - 2.0 * margin) / style.block).floor().max(1.0) as usize + 1;
    let rows = ((size[1] - 2.0 * margin) / style.block).floor().max(1.0) as usize + 1;
    RoadGraph::grid(
        cols,
        rows,
        style.block,
        [margin, margin],
        style.jitter,
        style.drop_edges,
        rng,
    )
}

/// A car standing on the ground at `base` (x, y, ground z), heading `yaw`.
pub fn car(base: [f32; 3], yaw: f32, rng: &mut impl Rng) -> Object {
    let (len, width, height) = (
        rng.gen_range(3.8..5.0),
        rng.gen_range(1.7..2.0),
        rng.gen_range(1.4..1.9),
    );
    Object::solid(
        Shape::cuboid(
            [base[0], base[1], base[2] + 0.25 + height * 0.5],
            [len * 0.5, width * 0.5, height * 0.5],
            yaw,
        ),
        Material::METAL,
    )
}

/// Scaffolding in front of a building's street front: a see-through frame of poles and boards.
fn scaffolding(f: &Front) -> Object {
    let d = 0.9;
    Object::porous(
        Shape::cuboid(
            [
                f.centre[0] + f.out[0] * d,
                f.centre[1] + f.out[1] * d,
                f.centre[2] + f.height * 0.5,
            ],
            [f.width * 0.5, 0.6, f.height * 0.5],
            f.yaw,
        ),
        Material::METAL,
        0.6,
    )
}

/// Barriers and cones closing a stretch of a kerb-side lane.
fn roadworks(lane: &Lane, rng: &mut impl Rng) -> Vec<Object> {
    let length = rng.gen_range(8.0..lane.length.min(25.0));
    let s0 = rng.gen_range(0.0..(lane.length - length).max(0.01));
    let (c, s) = (lane.yaw.cos(), lane.yaw.sin());
    let mid = s0 + length * 0.5;
    let mut out = vec![Object::porous(
        Shape::cuboid(
            [
                lane.start[0] + c * mid,
                lane.start[1] + s * mid,
                lane.start[2] + 0.5,
            ],
            [length * 0.5, 0.05, 0.5],
            lane.yaw,
        ),
        Material::METAL,
        0.4,
    )];
    let mut along = s0;
    while along < s0 + length {
        out.push(Object::solid(
            Shape::Cylinder {
                x: lane.start[0] + c * along,
                y: lane.start[1] + s * along,
                radius: 0.15,
                z0: lane.start[2] - 0.2,
                z1: lane.start[2] + 0.7,
            },
            Material::METAL,
        ));
        along += 3.0;
    }
    out
}

/// Roads on both banks of the river, outer roads parallel to them, cross streets, and bridges.
fn riverside_roads(river: &River, size: [f32; 2], margin: f32, rw: f32) -> RoadGraph {
    let bank_off = river.half_width + river.bank + rw + 10.0;
    let outer_off = bank_off + 170.0;
    let step = 60.0;
    let n = ((size[0] - 2.0 * margin) / step).floor() as usize + 1;
    let offsets = [-outer_off, -bank_off, bank_off, outer_off];
    let mut nodes = vec![];
    for &off in &offsets {
        for i in 0..n {
            let x = margin + i as f32 * step;
            let y = (river.centre_y(x) + off).clamp(margin * 0.5, size[1] - margin * 0.5);
            nodes.push([x, y]);
        }
    }
    let id = |lane: usize, i: usize| lane * n + i;
    let mut edges = vec![];
    for lane in 0..offsets.len() {
        for i in 0..n - 1 {
            edges.push((id(lane, i), id(lane, i + 1)));
        }
    }
    // Cross streets between each bank road and its outer road, every 4 steps (240 m).
    for i in (0..n).step_by(4) {
        edges.push((id(0, i), id(1, i)));
        edges.push((id(2, i), id(3, i)));
    }
    // Bridges every 8 steps (480 m), offset from the cross streets.
    for i in (2..n).step_by(8) {
        edges.push((id(1, i), id(2, i)));
    }
    RoadGraph::new(nodes, edges)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::date::Calendar;

    fn town(kind: TownKind, off: &[Mechanism]) -> Town {
        Town::generate(kind, [500.0, 500.0], 11, &Realism::without(off))
    }

    fn date(run: usize, calendar: Calendar) -> Date {
        Date::of(3, "t", run, 4, calendar, 0.5)
    }

    /// Distinct (rounded) depths of the buildings' main volumes.
    fn depths(t: &Town) -> usize {
        let mut d: Vec<i64> = t
            .buildings
            .iter()
            .filter_map(|parts| match parts[0].shape {
                Shape::Box { half, .. } => Some((half[1] * 100.0) as i64),
                _ => None,
            })
            .collect();
        d.sort_unstable();
        d.dedup();
        d.len()
    }

    #[test]
    fn aliasing_repeats_a_few_building_types() {
        // Terraces of one house type per street side have a handful of depths; without
        // aliasing every house draws its own.
        let aliased = town(TownKind::OldTown, &[]);
        let free = town(TownKind::OldTown, &[Mechanism::Aliasing]);
        assert!(aliased.buildings.len() > 50 && free.buildings.len() > 50);
        assert!(depths(&aliased) <= 6, "{}", depths(&aliased));
        assert!(depths(&free) > 30, "{}", depths(&free));
    }

    #[test]
    fn facade_relief_adds_windows_and_street_front_details() {
        let relief = town(TownKind::OldTown, &[]);
        let plain = town(TownKind::OldTown, &[Mechanism::FacadeRelief]);
        let windows = |t: &Town| {
            t.buildings
                .iter()
                .flatten()
                .filter(|o| o.facade.is_some())
                .count()
        };
        let parts = |t: &Town| t.buildings.iter().map(Vec::len).sum::<usize>();
        assert_eq!(windows(&plain), 0);
        assert!(windows(&relief) > 50);
        assert!(
            parts(&relief) > parts(&plain) + 20,
            "bays, balconies, awnings"
        );
    }

    #[test]
    fn vegetation_makes_irregular_crowns_hedges_and_bushes() {
        let green = town(TownKind::Residential, &[]);
        let plain = town(TownKind::Residential, &[Mechanism::Vegetation]);
        assert!(green.trees.iter().all(|t| t.lobes.len() >= 3));
        assert!(plain.trees.iter().all(|t| t.lobes.len() == 1));
        let porous_boxes = |t: &Town| {
            t.fixed
                .iter()
                .filter(|o| o.material == Material::VEGETATION)
                .count()
        };
        assert_eq!(porous_boxes(&plain), 0);
        assert!(porous_boxes(&green) > 30, "hedges and bushes");
    }

    #[test]
    fn street_furniture_stands_along_the_pavements() {
        let with = town(TownKind::CityBlocks, &[]);
        let without = town(TownKind::CityBlocks, &[Mechanism::StreetFurniture]);
        assert!(
            with.fixed.len() > without.fixed.len() + 100,
            "{} vs {}",
            with.fixed.len(),
            without.fixed.len()
        );
    }

    #[test]
    fn dates_a_year_apart_change_foliage_days_apart_do_not() {
        let year: Vec<f32> = (0..4)
            .map(|r| date(r, Calendar::Year).foliage.porosity)
            .collect();
        let days: Vec<f32> = (0..4)
            .map(|r| date(r, Calendar::Days).foliage.porosity)
            .collect();
        let spread = |v: &[f32]| {
            v.iter().fold(f32::MIN, |a, &b| a.max(b)) - v.iter().fold(f32::MAX, |a, &b| a.min(b))
        };
        // Some Oxford run is in winter (bare, see-through crowns), another in summer.
        assert!(spread(&year) > 0.4, "{year:?}");
        assert!(spread(&days) < 1e-6, "{days:?}");
        // Parked cars: the same ones within days, others a year later.
        let t = town(TownKind::Residential, &[]);
        let cars = |d: &Date| {
            t.world_on(d)
                .objects
                .iter()
                .filter(|o| o.material == Material::METAL && matches!(o.shape, Shape::Box { half, .. } if half[0] > 1.5 && half[1] > 0.8 && half[2] < 1.0))
                .map(|o| match o.shape {
                    Shape::Box { center, .. } => ((center[0] * 10.0) as i64, (center[1] * 10.0) as i64),
                    _ => unreachable!(),
                })
                .collect::<std::collections::HashSet<_>>()
        };
        let shared = |a: &Date, b: &Date| {
            let (a, b) = (cars(a), cars(b));
            a.intersection(&b).count() as f64 / a.len().max(1) as f64
        };
        let same_month = shared(&date(1, Calendar::Days), &date(2, Calendar::Days));
        let a_year = shared(&date(1, Calendar::Year), &date(2, Calendar::Year));
        assert!(same_month > 0.6 && a_year < 0.1, "{same_month} {a_year}");
    }
}
