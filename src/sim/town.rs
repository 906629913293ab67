//! Procedural towns: the static layout of an environment and its look on a given date.
//!
//! Each environment kind has a [`Style`] (block size, building footprints and heights, street
//! furniture, vegetation, terrain) so that the four benchmark environments differ the way old
//! town, modern city, river-side roads and campus / residential / business districts do. A
//! [`Town`] holds what stays put; [`Town::world_on`] adds what changes between traversals
//! (parked cars, foliage, a few rebuilt buildings) and returns a ray-castable [`World`].

use super::rng::{label, stream};
use super::roads::{dist, RoadGraph};
use super::world::{Ground, Material, Object, River, Shape, World};
use rand::Rng;
use std::ops::RangeInclusive;

/// The kinds of place the benchmark simulates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TownKind {
    /// Dense old town: narrow irregular streets, contiguous rows of mid-rise buildings, walls.
    OldTown,
    /// Modern city blocks: regular wide streets, tall detached buildings, street trees, poles.
    CityBlocks,
    /// Open roads along a river with bridges, embankments, fences and sparse trees.
    Riverside,
    /// University campus: large low buildings, lawns, many trees.
    University,
    /// Residential area: small houses, gardens, fences, dense trees.
    Residential,
    /// Business district: towers on a regular grid.
    Business,
}

/// The knobs that give a town its character.
#[derive(Clone, Debug)]
pub struct Style {
    pub block: f32,
    pub jitter: f32,
    pub drop_edges: f32,
    pub road_half_width: f32,
    pub setback: RangeInclusive<f32>,
    pub frontage: RangeInclusive<f32>,
    pub depth: RangeInclusive<f32>,
    pub height: RangeInclusive<f32>,
    pub gap: RangeInclusive<f32>,
    pub fill: f32,
    pub l_shaped: f32,
    pub podium: f32,
    pub glass: f32,
    pub tree_spacing: f32,
    pub tree_probability: f32,
    pub crown: RangeInclusive<f32>,
    pub pole_spacing: f32,
    pub wall_probability: f32,
    pub fence_probability: f32,
    pub parking_probability: f32,
    pub hill_amplitude: f32,
}

impl TownKind {
    pub fn style(self) -> Style {
        use TownKind::*;
        match self {
            OldTown => Style {
                block: 70.0,
                jitter: 12.0,
                drop_edges: 0.2,
                road_half_width: 4.0,
                setback: 0.5..=2.0,
                frontage: 6.0..=14.0,
                depth: 9.0..=16.0,
                height: 7.0..=16.0,
                gap: 0.0..=1.0,
                fill: 0.93,
                l_shaped: 0.2,
                podium: 0.0,
                glass: 0.05,
                tree_spacing: 30.0,
                tree_probability: 0.15,
                crown: 2.0..=3.5,
                pole_spacing: 35.0,
                wall_probability: 0.35,
                fence_probability: 0.05,
                parking_probability: 0.6,
                hill_amplitude: 1.5,
            },
            CityBlocks => Style {
                block: 110.0,
                jitter: 2.0,
                drop_edges: 0.05,
                road_half_width: 8.0,
                setback: 4.0..=10.0,
                frontage: 18.0..=45.0,
                depth: 15.0..=30.0,
                height: 15.0..=55.0,
                gap: 8.0..=22.0,
                fill: 0.8,
                l_shaped: 0.15,
                podium: 0.35,
                glass: 0.4,
                tree_spacing: 11.0,
                tree_probability: 0.75,
                crown: 1.8..=2.8,
                pole_spacing: 24.0,
                wall_probability: 0.05,
                fence_probability: 0.1,
                parking_probability: 0.15,
                hill_amplitude: 3.0,
            },
            Riverside => Style {
                block: 240.0,
                jitter: 0.0,
                drop_edges: 0.0,
                road_half_width: 6.0,
                setback: 6.0..=18.0,
                frontage: 12.0..=30.0,
                depth: 10.0..=20.0,
                height: 4.0..=12.0,
                gap: 20.0..=60.0,
                fill: 0.5,
                l_shaped: 0.1,
                podium: 0.0,
                glass: 0.1,
                tree_spacing: 28.0,
                tree_probability: 0.45,
                crown: 2.5..=4.5,
                pole_spacing: 30.0,
                wall_probability: 0.1,
                fence_probability: 0.5,
                parking_probability: 0.05,
                hill_amplitude: 0.6,
            },
            University => Style {
                block: 150.0,
                jitter: 15.0,
                drop_edges: 0.15,
                road_half_width: 5.0,
                setback: 8.0..=20.0,
                frontage: 25.0..=60.0,
                depth: 18.0..=40.0,
                height: 9.0..=24.0,
                gap: 10.0..=30.0,
                fill: 0.55,
                l_shaped: 0.35,
                podium: 0.0,
                glass: 0.2,
                tree_spacing: 9.0,
                tree_probability: 0.7,
                crown: 2.5..=4.5,
                pole_spacing: 30.0,
                wall_probability: 0.15,
                fence_probability: 0.05,
                parking_probability: 0.3,
                hill_amplitude: 2.0,
            },
            Residential => Style {
                block: 60.0,
                jitter: 6.0,
                drop_edges: 0.15,
                road_half_width: 3.5,
                setback: 3.0..=6.0,
                frontage: 7.0..=12.0,
                depth: 7.0..=12.0,
                height: 4.5..=9.0,
                gap: 3.0..=8.0,
                fill: 0.85,
                l_shaped: 0.25,
                podium: 0.0,
                glass: 0.05,
                tree_spacing: 8.0,
                tree_probability: 0.55,
                crown: 1.5..=3.0,
                pole_spacing: 30.0,
                wall_probability: 0.1,
                fence_probability: 0.6,
                parking_probability: 0.45,
                hill_amplitude: 1.0,
            },
            Business => Style {
                block: 90.0,
                jitter: 1.0,
                drop_edges: 0.05,
                road_half_width: 7.0,
                setback: 2.0..=6.0,
                frontage: 20.0..=40.0,
                depth: 18.0..=32.0,
                height: 30.0..=90.0,
                gap: 4.0..=14.0,
                fill: 0.92,
                l_shaped: 0.1,
                podium: 0.5,
                glass: 0.6,
                tree_spacing: 15.0,
                tree_probability: 0.3,
                crown: 1.5..=2.5,
                pole_spacing: 18.0,
                wall_probability: 0.0,
                fence_probability: 0.0,
                parking_probability: 0.1,
                hill_amplitude: 0.5,
            },
        }
    }
}

#[derive(Clone, Debug)]
struct Tree {
    x: f32,
    y: f32,
    z: f32,
    trunk: f32,
    crown: f32,
}

#[derive(Clone, Debug)]
struct ParkingSlot {
    x: f32,
    y: f32,
    z: f32,
    yaw: f32,
}

/// How a town looks on the date of one traversal.
#[derive(Clone, Copy, Debug)]
pub struct Date {
    /// Seed of this date's changes.
    pub seed: u64,
    /// Crown size relative to summer (winter foliage is thinner and smaller).
    pub foliage: f32,
    /// Probability that a beam passes through a crown.
    pub crown_porosity: f32,
    /// Probability that a parking slot is occupied.
    pub parking: f32,
    /// Probability that a building was rebuilt (height changed) or demolished.
    pub rebuilt: f32,
}

/// The static layout of a town.
pub struct Town {
    pub kind: TownKind,
    pub graph: RoadGraph,
    pub ground: Ground,
    pub extent: [f32; 2],
    pub road_half_width: f32,
    buildings: Vec<Vec<Object>>,
    fixed: Vec<Object>,
    trees: Vec<Tree>,
    parking: Vec<ParkingSlot>,
}

impl Town {
    /// Generates a town of `kind` covering about `size` metres square.
    pub fn generate(kind: TownKind, size: [f32; 2], seed: u64) -> Town {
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
        } else {
            let cols = ((size[0] - 2.0 * margin) / style.block).floor().max(1.0) as usize + 1;
            let rows = ((size[1] - 2.0 * margin) / style.block).floor().max(1.0) as usize + 1;
            RoadGraph::grid(
                cols,
                rows,
                style.block,
                [margin, margin],
                style.jitter,
                style.drop_edges,
                &mut rng,
            )
        };
        let mut town = Town {
            kind,
            graph,
            ground,
            extent: size,
            road_half_width: style.road_half_width,
            buildings: vec![],
            fixed: vec![],
            trees: vec![],
            parking: vec![],
        };
        town.furnish(&style, &mut rng);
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

    fn furnish(&mut self, s: &Style, rng: &mut impl Rng) {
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
                // Buildings along the block front.
                let mut along = end_margin + rng.gen_range(0.0..4.0);
                while along < len - end_margin {
                    let front = rng
                        .gen_range(s.frontage.clone())
                        .min(len - end_margin - along);
                    if front < 4.0 {
                        break;
                    }
                    let max_depth = (s.block * 0.5 - rw - s.setback.end() - 2.0).max(6.0);
                    let depth = rng.gen_range(s.depth.clone()).min(max_depth);
                    let setback = rng.gen_range(s.setback.clone());
                    let c = at(along + front * 0.5, side, rw + 2.0 + setback + depth * 0.5);
                    let place = rng.gen::<f32>() < s.fill && self.is_clear(c[0], c[1]);
                    if place {
                        let height = rng.gen_range(s.height.clone());
                        let parts = self.building(c, front, depth, height, yaw, side, n, s, rng);
                        self.buildings.push(parts);
                    }
                    along += front + rng.gen_range(s.gap.clone());
                }
                // Walls and fences at the front of the plots.
                let wall = rng.gen::<f32>() < s.wall_probability;
                let fence = !wall && rng.gen::<f32>() < s.fence_probability;
                if wall || fence {
                    let off = rw + 1.2 + rng.gen_range(0.0..1.0);
                    let mut along = end_margin;
                    while along < len - end_margin {
                        let seg = rng.gen_range(6.0..16.0f32).min(len - end_margin - along);
                        let c = at(along + seg * 0.5, side, off);
                        if self.is_clear(c[0], c[1]) {
                            let (h, material, porosity) = if wall {
                                (rng.gen_range(1.2..2.6), Material::CONCRETE, 0.0)
                            } else {
                                (rng.gen_range(1.0..1.6), Material::METAL, 0.55)
                            };
                            let z = self.ground.height(c[0], c[1]).0;
                            self.fixed.push(Object {
                                shape: Shape::cuboid(
                                    [c[0], c[1], z + h * 0.5 - 0.3],
                                    [seg * 0.5, 0.15, h * 0.5 + 0.3],
                                    yaw,
                                ),
                                material,
                                porosity,
                            });
                        }
                        along += seg + rng.gen_range(0.5..4.0);
                    }
                }
                // Street trees and poles on the pavement.
                if s.tree_spacing > 0.0 {
                    let mut along = end_margin * 0.5 + rng.gen_range(0.0..s.tree_spacing);
                    while along < len - end_margin * 0.5 {
                        let c = at(along, side, rw + 1.0 + rng.gen_range(0.0..0.6));
                        if rng.gen::<f32>() < s.tree_probability && self.is_clear(c[0], c[1]) {
                            self.trees.push(Tree {
                                x: c[0],
                                y: c[1],
                                z: self.ground.height(c[0], c[1]).0,
                                trunk: rng.gen_range(1.8..3.5),
                                crown: rng.gen_range(s.crown.clone()),
                            });
                        }
                        along += s.tree_spacing * rng.gen_range(0.7..1.3);
                    }
                }
                if s.pole_spacing > 0.0 {
                    let mut along = end_margin * 0.5 + rng.gen_range(0.0..s.pole_spacing);
                    while along < len - end_margin * 0.5 {
                        let c = at(along, side, rw + 0.6);
                        if self.is_clear(c[0], c[1]) {
                            let z = self.ground.height(c[0], c[1]).0;
                            let h = rng.gen_range(5.0..9.0);
                            self.fixed.push(Object {
                                shape: Shape::Cylinder {
                                    x: c[0],
                                    y: c[1],
                                    radius: 0.13,
                                    z0: z - 0.5,
                                    z1: z + h,
                                },
                                material: Material::METAL,
                                porosity: 0.0,
                            });
                        }
                        along += s.pole_spacing * rng.gen_range(0.8..1.2);
                    }
                }
                // Parking slots along the kerb.
                let mut along = end_margin;
                while along < len - end_margin - 5.0 {
                    let c = at(along + 2.5, side, rw - 1.1);
                    if self.is_clear(c[0], c[1]) {
                        self.parking.push(ParkingSlot {
                            x: c[0],
                            y: c[1],
                            z: self.ground.height(c[0], c[1]).0,
                            yaw,
                        });
                    }
                    along += 6.5;
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn building(
        &self,
        c: [f32; 2],
        front: f32,
        depth: f32,
        height: f32,
        yaw: f32,
        side: f32,
        n: [f32; 2],
        s: &Style,
        rng: &mut impl Rng,
    ) -> Vec<Object> {
        let z = self.ground.height(c[0], c[1]).0 - 1.0;
        let material = if rng.gen::<f32>() < s.glass {
            Material::GLASS
        } else {
            Material::BUILDING
        };
        let block = |cx: f32, cy: f32, hx: f32, hy: f32, z0: f32, h: f32| Object {
            shape: Shape::cuboid([cx, cy, z0 + h * 0.5], [hx, hy, h * 0.5], yaw),
            material,
            porosity: 0.0,
        };
        let mut parts = vec![];
        let r: f32 = rng.gen();
        if r < s.podium {
            // A low podium with a slimmer tower set back on top of it.
            let podium = rng.gen_range(4.0..8.0f32).min(height * 0.5);
            parts.push(block(c[0], c[1], front * 0.5, depth * 0.5, z, podium + 1.0));
            parts.push(block(
                c[0] + n[0] * side * depth * 0.1,
                c[1] + n[1] * side * depth * 0.1,
                front * 0.32,
                depth * 0.32,
                z,
                height + 1.0,
            ));
        } else if r < s.podium + s.l_shaped {
            // An L: the front wing plus a wing running back from one end.
            parts.push(block(
                c[0],
                c[1],
                front * 0.5,
                depth * 0.25,
                z,
                height + 1.0,
            ));
            let back = [
                c[0] + n[0] * side * depth * 0.25,
                c[1] + n[1] * side * depth * 0.25,
            ];
            let (cy, sy) = (yaw.cos(), yaw.sin());
            let shift = front * 0.3;
            parts.push(block(
                back[0] - cy * shift,
                back[1] - sy * shift,
                front * 0.2,
                depth * 0.5,
                z,
                height * rng.gen_range(0.6..1.0) + 1.0,
            ));
        } else {
            parts.push(block(c[0], c[1], front * 0.5, depth * 0.5, z, height + 1.0));
        }
        parts
    }

    fn add_bridge(&mut self, pa: [f32; 2], pb: [f32; 2], yaw: f32, len: f32, rw: f32) {
        let mid = [(pa[0] + pb[0]) * 0.5, (pa[1] + pb[1]) * 0.5];
        let deck_top = self
            .road_height(pa[0], pa[1])
            .max(self.road_height(pb[0], pb[1]));
        let half = [len * 0.5, rw + 1.5, 0.6];
        self.fixed.push(Object {
            shape: Shape::cuboid([mid[0], mid[1], deck_top - 0.6], half, yaw),
            material: Material::CONCRETE,
            porosity: 0.0,
        });
        let n = [-yaw.sin(), yaw.cos()];
        for side in [-1.0f32, 1.0] {
            let off = rw + 1.2;
            self.fixed.push(Object {
                shape: Shape::cuboid(
                    [
                        mid[0] + n[0] * side * off,
                        mid[1] + n[1] * side * off,
                        deck_top + 0.5,
                    ],
                    [len * 0.5, 0.1, 0.5],
                    yaw,
                ),
                material: Material::METAL,
                porosity: 0.3,
            });
        }
        for f in [0.35f32, 0.65] {
            let p = [pa[0] + (pb[0] - pa[0]) * f, pa[1] + (pb[1] - pa[1]) * f];
            self.fixed.push(Object {
                shape: Shape::Cylinder {
                    x: p[0],
                    y: p[1],
                    radius: 1.2,
                    z0: deck_top - 8.0,
                    z1: deck_top - 1.0,
                },
                material: Material::CONCRETE,
                porosity: 0.0,
            });
        }
    }

    /// The ray-castable world as it looks on `date`.
    pub fn world_on(&self, date: &Date) -> World {
        let mut rng = stream(date.seed, &[label("date")]);
        let mut objects = self.fixed.clone();
        for parts in &self.buildings {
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
            } else {
                objects.extend(parts.iter().cloned());
            }
        }
        for t in &self.trees {
            let crown = t.crown * date.foliage * rng.gen_range(0.9..1.1);
            objects.push(Object {
                shape: Shape::Cylinder {
                    x: t.x,
                    y: t.y,
                    radius: 0.18,
                    z0: t.z - 0.5,
                    z1: t.z + t.trunk + crown,
                },
                material: Material::VEGETATION,
                porosity: 0.0,
            });
            objects.push(Object {
                shape: Shape::Ellipsoid {
                    center: [t.x, t.y, t.z + t.trunk + crown],
                    radii: [crown, crown, crown * 1.2],
                },
                material: Material::VEGETATION,
                porosity: date.crown_porosity,
            });
        }
        for p in &self.parking {
            if rng.gen::<f32>() < date.parking {
                let shift = rng.gen_range(-0.8..0.8f32);
                let (c, s) = (p.yaw.cos(), p.yaw.sin());
                let (len, width, height) = (
                    rng.gen_range(3.8..5.0),
                    rng.gen_range(1.7..2.0),
                    rng.gen_range(1.4..1.9),
                );
                objects.push(Object {
                    shape: Shape::cuboid(
                        [p.x + c * shift, p.y + s * shift, p.z + 0.25 + height * 0.5],
                        [len * 0.5, width * 0.5, height * 0.5],
                        p.yaw + rng.gen_range(-0.05..0.05),
                    ),
                    material: Material::METAL,
                    porosity: 0.0,
                });
            }
        }
        World::new(self.ground.clone(), objects, self.extent)
    }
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
