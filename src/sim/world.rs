//! The geometry of a synthetic world and ray casting against it.
//!
//! A world is a height-field ground (gentle slopes, embankments, water that returns nothing) plus
//! a list of solid primitives: yaw-rotated boxes (buildings, walls, fences, cars, bridges),
//! vertical cylinders (trunks, poles) and axis-aligned ellipsoids (tree crowns). Primitives are
//! bucketed in a uniform 2D grid so that a ray only tests the objects of the cells it crosses.

/// A 3D vector in world coordinates (metres; x east-ish, y north-ish, z up).
pub type V3 = [f32; 3];

/// What a surface is made of: how strongly it reflects and whether it counts as ground.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    pub reflectivity: f32,
}

impl Material {
    pub const BUILDING: Material = Material { reflectivity: 0.5 };
    pub const GLASS: Material = Material { reflectivity: 0.15 };
    pub const VEGETATION: Material = Material { reflectivity: 0.7 };
    pub const METAL: Material = Material { reflectivity: 0.9 };
    pub const CONCRETE: Material = Material { reflectivity: 0.4 };
    pub const GROUND: Material = Material { reflectivity: 0.3 };
    pub const FABRIC: Material = Material { reflectivity: 0.6 };
}

/// A solid shape.
#[derive(Clone, Debug)]
pub enum Shape {
    /// A box rotated by `yaw` around the vertical axis through `center`.
    Box {
        center: V3,
        half: V3,
        cos: f32,
        sin: f32,
    },
    /// A vertical cylinder from `z0` to `z1`.
    Cylinder {
        x: f32,
        y: f32,
        radius: f32,
        z0: f32,
        z1: f32,
    },
    /// An axis-aligned ellipsoid.
    Ellipsoid { center: V3, radii: V3 },
}

impl Shape {
    pub fn cuboid(center: V3, half: V3, yaw: f32) -> Shape {
        Shape::Box {
            center,
            half,
            cos: yaw.cos(),
            sin: yaw.sin(),
        }
    }

    /// Axis-aligned bounding rectangle in the xy plane: (min, max).
    fn footprint(&self) -> ([f32; 2], [f32; 2]) {
        match *self {
            Shape::Box {
                center,
                half,
                cos,
                sin,
            } => {
                let ex = half[0] * cos.abs() + half[1] * sin.abs();
                let ey = half[0] * sin.abs() + half[1] * cos.abs();
                (
                    [center[0] - ex, center[1] - ey],
                    [center[0] + ex, center[1] + ey],
                )
            }
            Shape::Cylinder { x, y, radius, .. } => {
                ([x - radius, y - radius], [x + radius, y + radius])
            }
            Shape::Ellipsoid { center, radii } => (
                [center[0] - radii[0], center[1] - radii[1]],
                [center[0] + radii[0], center[1] + radii[1]],
            ),
        }
    }

    fn top(&self) -> f32 {
        match *self {
            Shape::Box { center, half, .. } => center[2] + half[2],
            Shape::Cylinder { z1, .. } => z1,
            Shape::Ellipsoid { center, radii } => center[2] + radii[2],
        }
    }

    /// Distance along the ray `o + t·d` (|d| = 1) to the first entry into the shape, if any
    /// with `t` in `(0, t_max)`, the surface normal there and, on a box's vertical face, the
    /// hit's horizontal coordinate along that face (NaN elsewhere).
    fn intersect(&self, o: V3, d: V3, t_max: f32) -> Option<(f32, V3, f32)> {
        match *self {
            Shape::Box {
                center,
                half,
                cos,
                sin,
            } => {
                // Into the box frame: rotate by -yaw around the centre.
                let (px, py) = (o[0] - center[0], o[1] - center[1]);
                let lo = [cos * px + sin * py, -sin * px + cos * py, o[2] - center[2]];
                let ld = [cos * d[0] + sin * d[1], -sin * d[0] + cos * d[1], d[2]];
                let (mut t0, mut t1) = (0.0f32, t_max);
                let mut axis = usize::MAX;
                let mut sign = 0.0;
                for a in 0..3 {
                    if ld[a].abs() < 1e-9 {
                        if lo[a].abs() > half[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[a];
                    let mut ta = (-half[a] - lo[a]) * inv;
                    let mut tb = (half[a] - lo[a]) * inv;
                    let mut s = -1.0;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                        s = 1.0;
                    }
                    if ta > t0 {
                        t0 = ta;
                        axis = a;
                        sign = s;
                    }
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                if axis == usize::MAX || t0 <= 1e-4 {
                    return None; // origin inside the box: no entry point
                }
                let (normal, u) = match axis {
                    0 => ([sign * cos, sign * sin, 0.0], lo[1] + t0 * ld[1] + half[1]),
                    1 => ([-sign * sin, sign * cos, 0.0], lo[0] + t0 * ld[0] + half[0]),
                    _ => ([0.0, 0.0, sign], f32::NAN),
                };
                Some((t0, normal, u))
            }
            Shape::Cylinder {
                x,
                y,
                radius,
                z0,
                z1,
            } => {
                let (px, py) = (o[0] - x, o[1] - y);
                let a = d[0] * d[0] + d[1] * d[1];
                if a < 1e-12 {
                    return None;
                }
                let b = px * d[0] + py * d[1];
                let c = px * px + py * py - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= 1e-4 || t >= t_max {
                    return None;
                }
                let z = o[2] + t * d[2];
                if z < z0 || z > z1 {
                    return None;
                }
                let (nx, ny) = (px + t * d[0], py + t * d[1]);
                Some((t, [nx / radius, ny / radius, 0.0], f32::NAN))
            }
            Shape::Ellipsoid { center, radii } => {
                let lo = [
                    (o[0] - center[0]) / radii[0],
                    (o[1] - center[1]) / radii[1],
                    (o[2] - center[2]) / radii[2],
                ];
                let ld = [d[0] / radii[0], d[1] / radii[1], d[2] / radii[2]];
                let a = dot(ld, ld);
                let b = dot(lo, ld);
                let c = dot(lo, lo) - 1.0;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= 1e-4 || t >= t_max {
                    return None;
                }
                let p = [lo[0] + t * ld[0], lo[1] + t * ld[1], lo[2] + t * ld[2]];
                let n = normalize([p[0] / radii[0], p[1] / radii[1], p[2] / radii[2]]);
                Some((t, n, f32::NAN))
            }
        }
    }
}

/// A solid object of the world.
#[derive(Clone, Debug)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
    /// Probability that a ray hitting the object passes through (foliage, fences); 0 for solids.
    pub porosity: f32,
    /// Windows on the object's vertical faces (buildings with facade relief).
    pub facade: Option<Facade>,
}

impl Object {
    pub fn solid(shape: Shape, material: Material) -> Object {
        Object {
            shape,
            material,
            porosity: 0.0,
            facade: None,
        }
    }

    pub fn porous(shape: Shape, material: Material, porosity: f32) -> Object {
        Object {
            porosity,
            ..Object::solid(shape, material)
        }
    }
}

/// A regular pattern of recessed glass windows on a building's walls: storeys of `storey`
/// metres from `base`, a window every `pitch` metres along the wall.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Facade {
    pub base: f32,
    pub storey: f32,
    pub sill: f32,
    pub window_height: f32,
    pub pitch: f32,
    pub window_width: f32,
    /// Offset of the pattern along the wall.
    pub phase: f32,
    /// How far the panes sit behind the wall.
    pub recess: f32,
    /// The ground floor is one shop window per pitch instead of a row of windows.
    pub shop_front: bool,
}

impl Facade {
    /// Whether the wall point at horizontal coordinate `u` and height `z` lies in a window.
    pub fn is_window(&self, u: f32, z: f32) -> bool {
        let h = z - self.base;
        if h < 0.0 || !u.is_finite() {
            return false;
        }
        let along = (u + self.phase).rem_euclid(self.pitch);
        if h < self.storey && self.shop_front {
            return h > 0.4 && h < self.storey - 0.5 && along > 0.3 && along < self.pitch - 0.3;
        }
        let level = h.rem_euclid(self.storey);
        along < self.window_width && level > self.sill && level < self.sill + self.window_height
    }
}

/// A river: a band around a polyline where the ground dips under water level.
#[derive(Clone, Debug)]
pub struct River {
    /// Centre line, as a function y = a + b·x + c·sin(x / wavelength).
    pub a: f32,
    pub b: f32,
    pub c: f32,
    pub wavelength: f32,
    pub half_width: f32,
    /// Width of the sloped embankment on each side.
    pub bank: f32,
    /// Depth of the water surface below the surrounding ground.
    pub depth: f32,
}

impl River {
    pub fn centre_y(&self, x: f32) -> f32 {
        self.a + self.b * x + self.c * (x / self.wavelength).sin()
    }

    /// Signed lateral distance of (x, y) from the centre line (approximately, along y).
    pub fn offset(&self, x: f32, y: f32) -> f32 {
        let slope = self.b + self.c / self.wavelength * (x / self.wavelength).cos();
        (y - self.centre_y(x)) / (1.0 + slope * slope).sqrt()
    }
}

/// The ground: a smooth height field with optional river.
#[derive(Clone, Debug)]
pub struct Ground {
    /// Sum of sinusoids: (amplitude, kx, ky, phase).
    pub waves: Vec<(f32, f32, f32, f32)>,
    pub river: Option<River>,
}

impl Ground {
    fn base_height(&self, x: f32, y: f32) -> f32 {
        self.waves
            .iter()
            .map(|&(a, kx, ky, p)| a * (kx * x + ky * y + p).sin())
            .sum()
    }

    /// Height of the terrain (or water surface) at (x, y), and whether it is water.
    pub fn height(&self, x: f32, y: f32) -> (f32, bool) {
        let h = self.base_height(x, y);
        match &self.river {
            Some(r) => {
                let off = r.offset(x, y).abs();
                if off < r.half_width {
                    (h - r.depth, true)
                } else if off < r.half_width + r.bank {
                    let f = (off - r.half_width) / r.bank;
                    (h - r.depth * (1.0 - f), false)
                } else {
                    (h, false)
                }
            }
            None => (h, false),
        }
    }

    /// An upper bound of |∇h|, used for safe ray marching.
    fn lipschitz(&self) -> f32 {
        let waves: f32 = self
            .waves
            .iter()
            .map(|&(a, kx, ky, _)| a.abs() * (kx * kx + ky * ky).sqrt())
            .sum();
        let bank = self
            .river
            .as_ref()
            .map(|r| 1.2 * r.depth / r.bank)
            .unwrap_or(0.0);
        waves + bank + 1e-3
    }
}

/// The ground sampled on a 1 m grid: ray marching interpolates it bilinearly instead of
/// evaluating the analytic terrain (sines) at every step.
struct HeightGrid {
    cols: usize,
    rows: usize,
    height: Vec<f32>,
    water: Vec<bool>,
}

impl HeightGrid {
    const CELL: f32 = 1.0;

    fn new(ground: &Ground, extent: [f32; 2]) -> HeightGrid {
        let cols = (extent[0] / Self::CELL).ceil() as usize + 2;
        let rows = (extent[1] / Self::CELL).ceil() as usize + 2;
        let mut height = Vec::with_capacity(cols * rows);
        let mut water = Vec::with_capacity(cols * rows);
        for r in 0..rows {
            for c in 0..cols {
                let (h, w) = ground.height(c as f32 * Self::CELL, r as f32 * Self::CELL);
                height.push(h);
                water.push(w);
            }
        }
        HeightGrid {
            cols,
            rows,
            height,
            water,
        }
    }

    /// Interpolated height and water flag, or `None` outside the grid.
    fn sample(&self, x: f32, y: f32) -> Option<(f32, bool)> {
        let (fx, fy) = (x / Self::CELL, y / Self::CELL);
        if fx < 0.0 || fy < 0.0 {
            return None;
        }
        let (c, r) = (fx as usize, fy as usize);
        if c + 1 >= self.cols || r + 1 >= self.rows {
            return None;
        }
        let (tx, ty) = (fx - c as f32, fy - r as f32);
        let k = r * self.cols + c;
        let h = &self.height;
        let top = h[k] + (h[k + 1] - h[k]) * tx;
        let bottom = h[k + self.cols] + (h[k + self.cols + 1] - h[k + self.cols]) * tx;
        let nearest = k + (tx > 0.5) as usize + if ty > 0.5 { self.cols } else { 0 };
        Some((top + (bottom - top) * ty, self.water[nearest]))
    }
}

/// What a ray hit.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f32,
    pub normal: V3,
    pub material: Material,
    pub porosity: f32,
    /// A window pane: glass returns little of the beam.
    pub glass: bool,
}

/// A world ready for ray casting.
pub struct World {
    pub ground: Ground,
    pub objects: Vec<Object>,
    pub extent: [f32; 2],
    cell: f32,
    cols: usize,
    rows: usize,
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
    max_height: f32,
    ground_lipschitz: f32,
    height_grid: HeightGrid,
}

impl World {
    /// Builds the grid acceleration structure over `objects` inside `[0, extent]²`.
    pub fn new(ground: Ground, objects: Vec<Object>, extent: [f32; 2]) -> World {
        let cell = 6.0;
        let cols = (extent[0] / cell).ceil().max(1.0) as usize;
        let rows = (extent[1] / cell).ceil().max(1.0) as usize;
        let mut counts = vec![0u32; cols * rows + 1];
        let range = |o: &Object| {
            let (lo, hi) = o.shape.footprint();
            let c0 = ((lo[0] / cell).floor().max(0.0) as usize).min(cols - 1);
            let c1 = ((hi[0] / cell).floor().max(0.0) as usize).min(cols - 1);
            let r0 = ((lo[1] / cell).floor().max(0.0) as usize).min(rows - 1);
            let r1 = ((hi[1] / cell).floor().max(0.0) as usize).min(rows - 1);
            (c0, c1, r0, r1)
        };
        for o in &objects {
            let (c0, c1, r0, r1) = range(o);
            for r in r0..=r1 {
                for c in c0..=c1 {
                    counts[r * cols + c + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut fill = counts.clone();
        let mut items = vec![0u32; *counts.last().unwrap() as usize];
        for (i, o) in objects.iter().enumerate() {
            let (c0, c1, r0, r1) = range(o);
            for r in r0..=r1 {
                for c in c0..=c1 {
                    let slot = &mut fill[r * cols + c];
                    items[*slot as usize] = i as u32;
                    *slot += 1;
                }
            }
        }
        let max_height = objects.iter().map(|o| o.shape.top()).fold(0.0f32, f32::max)
            + ground.waves.iter().map(|w| w.0.abs()).sum::<f32>();
        let ground_lipschitz = ground.lipschitz();
        let height_grid = HeightGrid::new(&ground, extent);
        World {
            ground,
            objects,
            extent,
            cell,
            cols,
            rows,
            cell_start: counts,
            cell_items: items,
            max_height,
            ground_lipschitz,
            height_grid,
        }
    }

    /// The objects whose footprint overlaps the grid cell containing (x, y).
    pub fn objects_near(&self, x: f32, y: f32) -> impl Iterator<Item = &Object> {
        let c = ((x / self.cell).floor().max(0.0) as usize).min(self.cols - 1);
        let r = ((y / self.cell).floor().max(0.0) as usize).min(self.rows - 1);
        let k = r * self.cols + c;
        let (s, e) = (self.cell_start[k] as usize, self.cell_start[k + 1] as usize);
        self.cell_items[s..e]
            .iter()
            .map(move |&i| &self.objects[i as usize])
    }

    /// Casts the ray `o + t·d` (|d| = 1) up to `t_max` against the world and the transient
    /// objects `extra` (vehicles passing by); `pass` decides, for a porous object, whether the
    /// ray passes through it (called with the object's porosity).
    pub fn cast(
        &self,
        o: V3,
        d: V3,
        t_max: f32,
        extra: &[Object],
        pass: &mut impl FnMut(f32) -> bool,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut limit = t_max;
        for obj in extra {
            if let Some((t, normal, _)) = obj.shape.intersect(o, d, limit) {
                if !(obj.porosity > 0.0 && pass(obj.porosity)) {
                    limit = t;
                    best = Some(Hit {
                        t,
                        normal,
                        material: obj.material,
                        porosity: obj.porosity,
                        glass: false,
                    });
                }
            }
        }
        // 2D DDA over the grid cells the ray crosses.
        let dxy = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let mut cx = (o[0] / self.cell).floor() as i64;
        let mut cy = (o[1] / self.cell).floor() as i64;
        let step_x: i64 = if d[0] >= 0.0 { 1 } else { -1 };
        let step_y: i64 = if d[1] >= 0.0 { 1 } else { -1 };
        let next_boundary = |c: i64, s: i64| (c + if s > 0 { 1 } else { 0 }) as f32 * self.cell;
        let mut t_next_x = if d[0].abs() > 1e-9 {
            (next_boundary(cx, step_x) - o[0]) / d[0]
        } else {
            f32::INFINITY
        };
        let mut t_next_y = if d[1].abs() > 1e-9 {
            (next_boundary(cy, step_y) - o[1]) / d[1]
        } else {
            f32::INFINITY
        };
        let dt_x = if d[0].abs() > 1e-9 {
            self.cell / d[0].abs()
        } else {
            f32::INFINITY
        };
        let dt_y = if d[1].abs() > 1e-9 {
            self.cell / d[1].abs()
        } else {
            f32::INFINITY
        };
        let mut t_cell_start = 0.0f32;
        loop {
            if t_cell_start >= limit {
                break;
            }
            if d[2] > 0.0 && o[2] + t_cell_start * d[2] > self.max_height {
                break;
            }
            let inside =
                cx >= 0 && cy >= 0 && (cx as usize) < self.cols && (cy as usize) < self.rows;
            if inside {
                let k = cy as usize * self.cols + cx as usize;
                let (s, e) = (self.cell_start[k] as usize, self.cell_start[k + 1] as usize);
                for &i in &self.cell_items[s..e] {
                    let obj = &self.objects[i as usize];
                    if let Some((t, normal, u)) = obj.shape.intersect(o, d, limit) {
                        if t < limit && !(obj.porosity > 0.0 && pass(obj.porosity)) {
                            limit = t;
                            best = Some(Hit {
                                t,
                                normal,
                                material: obj.material,
                                porosity: obj.porosity,
                                glass: false,
                            });
                            if let Some(f) = &obj.facade {
                                if f.is_window(u, o[2] + t * d[2]) {
                                    // The pane sits behind the wall: the beam travels on.
                                    let cos = (-dot(normal, d)).max(0.2);
                                    let hit = best.as_mut().expect("just set");
                                    hit.t += f.recess / cos;
                                    hit.glass = true;
                                }
                            }
                        }
                    }
                }
            } else if dxy < 1e-9 {
                break;
            }
            let t_cell_end = t_next_x.min(t_next_y);
            if best.is_some() && limit <= t_cell_end {
                break;
            }
            if t_next_x < t_next_y {
                cx += step_x;
                t_next_x += dt_x;
            } else {
                cy += step_y;
                t_next_y += dt_y;
            }
            t_cell_start = t_cell_end;
            if !t_cell_start.is_finite() {
                break;
            }
        }
        match self.cast_ground(o, d, limit) {
            Some(Some(g)) => Some(g),
            Some(None) => None, // water: the beam is lost
            None => best,
        }
    }

    fn ground_at(&self, x: f32, y: f32) -> (f32, bool) {
        self.height_grid
            .sample(x, y)
            .unwrap_or_else(|| self.ground.height(x, y))
    }

    /// Marches the ray against the height field. `None`: no ground before `t_max`;
    /// `Some(None)`: the ray hits water (no return); `Some(Some(hit))`: ground.
    fn cast_ground(&self, o: V3, d: V3, t_max: f32) -> Option<Option<Hit>> {
        let dxy = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let closing = self.ground_lipschitz * dxy - d[2];
        if closing <= 0.0 {
            return None;
        }
        let mut t = 0.0f32;
        for _ in 0..200 {
            let (x, y, z) = (o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]);
            let (h, water) = self.ground_at(x, y);
            let gap = z - h;
            if gap < 0.005 {
                if water {
                    return Some(None);
                }
                let e = 0.5;
                let hx = self.ground_at(x + e, y).0 - self.ground_at(x - e, y).0;
                let hy = self.ground_at(x, y + e).0 - self.ground_at(x, y - e).0;
                let normal = normalize([-hx / (2.0 * e), -hy / (2.0 * e), 1.0]);
                return Some(Some(Hit {
                    t,
                    normal,
                    material: Material::GROUND,
                    porosity: 0.0,
                    glass: false,
                }));
            }
            t += (gap / closing).max(0.002);
            if t >= t_max {
                return None;
            }
        }
        None
    }
}

pub fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn normalize(v: V3) -> V3 {
    let n = dot(v, v).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat() -> Ground {
        Ground {
            waves: vec![],
            river: None,
        }
    }

    fn solid(shape: Shape) -> Object {
        Object::solid(shape, Material::BUILDING)
    }

    #[test]
    fn ray_hits_rotated_box_front_face() {
        let b = solid(Shape::cuboid([50.0, 50.0, 5.0], [2.0, 10.0, 5.0], 0.3));
        let w = World::new(flat(), vec![b], [100.0, 100.0]);
        let hit = w
            .cast([10.0, 50.0, 2.0], [1.0, 0.0, 0.0], 100.0, &[], &mut |_| {
                false
            })
            .unwrap();
        // Front face of a box rotated by 0.3 rad, half-depth 2 along its local x.
        let expected = 50.0 - 10.0 - 2.0 / 0.3f32.cos();
        assert!((hit.t - expected).abs() < 1e-3, "t = {}", hit.t);
        assert!(hit.normal[0] < 0.0);
    }

    #[test]
    fn downward_ray_hits_flat_ground_at_the_right_range() {
        let w = World::new(flat(), vec![], [100.0, 100.0]);
        let d = normalize([1.0, 0.0, -0.2]);
        let hit = w
            .cast([10.0, 10.0, 2.0], d, 100.0, &[], &mut |_| false)
            .unwrap();
        let expected = 2.0 / 0.2 * (1.0f32 + 0.04).sqrt();
        assert!((hit.t - expected).abs() < 0.05, "t = {}", hit.t);
    }

    #[test]
    fn water_returns_nothing_and_sky_returns_nothing() {
        let ground = Ground {
            waves: vec![],
            river: Some(River {
                a: 50.0,
                b: 0.0,
                c: 0.0,
                wavelength: 1.0,
                half_width: 20.0,
                bank: 5.0,
                depth: 2.0,
            }),
        };
        let w = World::new(ground, vec![], [100.0, 100.0]);
        let down = normalize([0.0, 1.0, -0.3]);
        assert!(w
            .cast([50.0, 40.0, 2.0], down, 100.0, &[], &mut |_| false)
            .is_none());
        assert!(w
            .cast([50.0, 10.0, 2.0], [0.0, 0.0, 1.0], 100.0, &[], &mut |_| {
                false
            })
            .is_none());
    }

    #[test]
    fn windows_are_recessed_glass() {
        // A wall facing −x at x = 40 with a window every 3 m (1.5 m wide) from 1 m to 2.5 m.
        let facade = Facade {
            base: 0.0,
            storey: 3.0,
            sill: 1.0,
            window_height: 1.5,
            pitch: 3.0,
            window_width: 1.5,
            phase: 0.0,
            recess: 0.25,
            shop_front: false,
        };
        let wall = Object {
            facade: Some(facade),
            ..solid(Shape::cuboid([50.0, 50.0, 5.0], [10.0, 20.0, 5.0], 0.0))
        };
        let w = World::new(flat(), vec![wall], [100.0, 100.0]);
        // u runs along the face from its edge at y = 30: y = 30.5 is inside a window.
        let window = w
            .cast([10.0, 30.5, 1.5], [1.0, 0.0, 0.0], 100.0, &[], &mut |_| {
                false
            })
            .unwrap();
        let brick = w
            .cast([10.0, 32.5, 1.5], [1.0, 0.0, 0.0], 100.0, &[], &mut |_| {
                false
            })
            .unwrap();
        assert!(window.glass && !brick.glass);
        assert!((brick.t - 30.0).abs() < 1e-3 && (window.t - 30.25).abs() < 1e-3);
    }

    #[test]
    fn transient_objects_are_hit_too() {
        let w = World::new(flat(), vec![], [100.0, 100.0]);
        let car = solid(Shape::cuboid([30.0, 10.0, 1.0], [2.0, 1.0, 1.0], 0.0));
        let hit = w
            .cast(
                [10.0, 10.0, 1.0],
                [1.0, 0.0, 0.0],
                100.0,
                &[car],
                &mut |_| false,
            )
            .unwrap();
        assert!((hit.t - 18.0).abs() < 1e-3);
    }

    #[test]
    fn cylinder_and_ellipsoid_are_hit_from_outside() {
        let objects = vec![
            solid(Shape::Cylinder {
                x: 30.0,
                y: 10.0,
                radius: 1.0,
                z0: 0.0,
                z1: 5.0,
            }),
            solid(Shape::Ellipsoid {
                center: [10.0, 30.0, 5.0],
                radii: [2.0, 2.0, 3.0],
            }),
        ];
        let w = World::new(flat(), objects, [60.0, 60.0]);
        let h = w
            .cast([10.0, 10.0, 2.0], [1.0, 0.0, 0.0], 100.0, &[], &mut |_| {
                false
            })
            .unwrap();
        assert!((h.t - 19.0).abs() < 1e-3);
        let h = w
            .cast([10.0, 10.0, 5.0], [0.0, 1.0, 0.0], 100.0, &[], &mut |_| {
                false
            })
            .unwrap();
        assert!((h.t - 18.0).abs() < 1e-3);
    }
}
