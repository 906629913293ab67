//! A uniform-grid spatial index over 2D positions, for radius queries in O(neighbours).

use std::collections::HashMap;

pub struct GridIndex<'a> {
    positions: &'a [[f64; 2]],
    cell: f64,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

impl<'a> GridIndex<'a> {
    /// Indexes `positions` with square cells of edge `cell` (best: the query radius).
    pub fn new(positions: &'a [[f64; 2]], cell: f64) -> GridIndex<'a> {
        let mut cells: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, p) in positions.iter().enumerate() {
            cells.entry(key(p, cell)).or_default().push(i as u32);
        }
        GridIndex {
            positions,
            cell,
            cells,
        }
    }

    /// Indices of the positions within `radius` (inclusive) of `p`, ascending.
    pub fn within(&self, p: [f64; 2], radius: f64) -> Vec<u32> {
        let reach = (radius / self.cell).ceil() as i64;
        let (cx, cy) = key(&p, self.cell);
        let r2 = radius * radius;
        let mut out = vec![];
        for dy in -reach..=reach {
            for dx in -reach..=reach {
                if let Some(items) = self.cells.get(&(cx + dx, cy + dy)) {
                    out.extend(items.iter().copied().filter(|&i| {
                        let q = self.positions[i as usize];
                        (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= r2
                    }));
                }
            }
        }
        out.sort_unstable();
        out
    }
}

fn key(p: &[f64; 2], cell: f64) -> (i64, i64) {
    ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64)
}

pub fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}
