//! A vehicle's traversal of a route, and the traffic it meets.
//!
//! [`Drive`] gives the true pose of the sensor along the route (lane offset, slow drift in the
//! lane, a little heading wobble) and the pose the vehicle believes it has (a smooth odometry
//! error). [`Traffic`] is the oncoming cars of one traversal: where each is at any time, as
//! transient objects to cast a sweep against.

use super::roads::Route;
use super::sensor::SensorPose;
use super::town::{car, Town};
use super::world::Object;
use rand::Rng;

/// A vehicle's traversal of a route: lane offset, slow drift and a smoothly wrong pose estimate.
pub struct Drive<'a> {
    pub town: &'a Town,
    pub route: &'a Route,
    lane: f32,
    /// How far the vehicle moves across its side of a multi-lane road when it changes lanes.
    lanes: f32,
    drift: f32,
    phase: [f32; 5],
}

impl<'a> Drive<'a> {
    pub fn new(town: &'a Town, route: &'a Route, rng: &mut impl Rng) -> Drive<'a> {
        let rw = town.road_half_width;
        Drive {
            town,
            route,
            lane: -rw * 0.5 + rng.gen_range(-0.5..0.5),
            lanes: (rw * 0.5 - 1.5).max(0.0) * rng.gen_range(0.5..1.0),
            drift: rng.gen_range(0.2..0.5),
            phase: [0.0; 5].map(|_| rng.gen_range(0.0..std::f32::consts::TAU)),
        }
    }

    /// Offset from the road's centre line at arc length `s` (negative: the right-hand side):
    /// lane changes every few hundred metres on wide roads, a slow drift within the lane.
    fn offset(&self, s: f32) -> f32 {
        self.lane
            + self.lanes * (s / 120.0 + self.phase[4]).sin().clamp(-0.8, 0.8) / 0.8
            + self.drift * (s / 90.0 + self.phase[0]).sin()
    }

    /// True pose of a sensor `height` above the road at arc length `s`.
    pub fn pose(&self, s: f32, height: f32) -> SensorPose {
        let (p, heading) = self.route.at(s);
        let off = self.offset(s);
        let (nx, ny) = (-heading.sin(), heading.cos());
        let (x, y) = (p[0] + nx * off, p[1] + ny * off);
        SensorPose {
            position: [x, y, self.town.road_height(x, y) + height],
            yaw: heading + 0.01 * (s / 35.0 + self.phase[1]).sin(),
        }
    }

    /// The pose the vehicle believes it has (odometry / INS error, smooth in s).
    pub fn estimated(&self, s: f32, height: f32) -> SensorPose {
        let mut p = self.pose(s, height);
        p.position[0] += 0.08 * (s / 23.0 + self.phase[2]).sin();
        p.position[1] += 0.08 * (s / 29.0 + self.phase[3]).cos();
        p.yaw += 0.003 * (s / 41.0 + self.phase[2]).sin();
        p
    }
}

/// One vehicle of the traffic: where it is on the route at time 0, its velocity along the
/// route (negative: oncoming), its offset from the centre line, and its body.
struct Vehicle {
    start: f32,
    velocity: f32,
    offset: f32,
    body: Object,
}

/// The traffic of one traversal: oncoming vehicles in the other half of the road and vehicles
/// going the same way in the next lane, about one every `spacing` metres each; a tenth of
/// them buses and lorries, as tall as a ground floor and long enough to hide a facade.
pub struct Traffic {
    vehicles: Vec<Vehicle>,
}

impl Traffic {
    /// No traffic.
    pub fn none() -> Traffic {
        Traffic { vehicles: vec![] }
    }

    pub fn new(town: &Town, route: &Route, spacing: f32, rng: &mut impl Rng) -> Traffic {
        let rw = town.road_half_width;
        let mut vehicles = vec![];
        // Oncoming vehicles keep coming from beyond the route's end as long as the drive lasts.
        for oncoming in [true, false] {
            let mut at = rng.gen_range(0.0..spacing);
            let (until, offset) = if oncoming {
                (route.length() * 2.5, rw * 0.5)
            } else {
                (
                    route.length(),
                    -rw * 0.5 - rng.gen_range(-1.0..1.0) * (rw * 0.3),
                )
            };
            while at < until {
                let speed = rng.gen_range(6.0..12.0);
                let body = if rng.gen::<f32>() < 0.1 {
                    lorry(rng)
                } else {
                    car([0.0, 0.0, 0.0], 0.0, rng)
                };
                vehicles.push(Vehicle {
                    start: at,
                    velocity: if oncoming { -speed } else { speed },
                    offset,
                    body,
                });
                at += spacing * rng.gen_range(0.4..1.6);
            }
        }
        Traffic { vehicles }
    }

    /// The vehicles within `radius` of arc length `s` at time `t` (seconds since the drive
    /// began), placed on the route.
    pub fn near(&self, drive: &Drive, s: f32, t: f32, radius: f32) -> Vec<Object> {
        let mut out = vec![];
        for v in &self.vehicles {
            let arc = v.start + v.velocity * t;
            // A vehicle overlapping the ego vehicle's own place is not drawn.
            if (arc - s).abs() > radius || (arc - s).abs() < 6.0 && v.velocity > 0.0 {
                continue;
            }
            if arc < 0.0 || arc > drive.route.length() {
                continue;
            }
            let (p, heading) = drive.route.at(arc);
            let (nx, ny) = (-heading.sin(), heading.cos());
            let (x, y) = (p[0] + nx * v.offset, p[1] + ny * v.offset);
            let z = drive.town.road_height(x, y);
            let mut body = v.body.clone();
            if let super::world::Shape::Box {
                center, cos, sin, ..
            } = &mut body.shape
            {
                center[0] += x;
                center[1] += y;
                center[2] += z;
                let yaw = if v.velocity < 0.0 {
                    heading + std::f32::consts::PI
                } else {
                    heading
                };
                *cos = yaw.cos();
                *sin = yaw.sin();
            }
            out.push(body);
        }
        out
    }
}

/// A bus or lorry at the origin.
fn lorry(rng: &mut impl Rng) -> Object {
    let (len, width, height) = (
        rng.gen_range(9.0..12.0),
        rng.gen_range(2.4..2.6),
        rng.gen_range(3.0..3.4),
    );
    Object::solid(
        super::world::Shape::cuboid(
            [0.0, 0.0, 0.3 + height * 0.5],
            [len * 0.5, width * 0.5, height * 0.5],
            0.0,
        ),
        super::world::Material::METAL,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::realism::Realism;
    use crate::sim::style::TownKind;
    use rand::SeedableRng;

    #[test]
    fn traffic_passes_by_and_changes_from_scan_to_scan() {
        let town = Town::generate(TownKind::CityBlocks, [600.0, 600.0], 3, &Realism::full());
        let path =
            town.graph
                .random_walk(0, 1500.0, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let route = Route::new(town.graph.polyline(&path));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let drive = Drive::new(&town, &route, &mut rng);
        let traffic = Traffic::new(&town, &route, 40.0, &mut rng);
        let counts: Vec<usize> = (0..20)
            .map(|k| {
                traffic
                    .near(
                        &drive,
                        200.0 + k as f32 * 40.0,
                        (200.0 + k as f32 * 40.0) / 8.0,
                        60.0,
                    )
                    .len()
            })
            .collect();
        assert!(counts.iter().sum::<usize>() > 20, "{counts:?}");
        let a = traffic.near(&drive, 400.0, 50.0, 60.0);
        let b = traffic.near(&drive, 400.0, 51.0, 60.0);
        let centre = |o: &Object| match o.shape {
            super::super::world::Shape::Box { center, .. } => center,
            _ => unreachable!(),
        };
        assert!(
            a.iter().zip(&b).any(|(x, y)| centre(x) != centre(y)),
            "vehicles move"
        );
        assert!(Traffic::none().near(&drive, 400.0, 50.0, 60.0).is_empty());
    }
}
