//! Road networks and the routes a vehicle drives through them.

use rand::seq::SliceRandom;
use rand::Rng;
use std::collections::VecDeque;

/// An undirected road graph embedded in the plane.
#[derive(Clone, Debug, Default)]
pub struct RoadGraph {
    pub nodes: Vec<[f32; 2]>,
    pub edges: Vec<(usize, usize)>,
    adjacency: Vec<Vec<usize>>,
}

impl RoadGraph {
    pub fn new(nodes: Vec<[f32; 2]>, edges: Vec<(usize, usize)>) -> RoadGraph {
        let mut adjacency = vec![Vec::new(); nodes.len()];
        for &(a, b) in &edges {
            adjacency[a].push(b);
            adjacency[b].push(a);
        }
        RoadGraph {
            nodes,
            edges,
            adjacency,
        }
    }

    /// A jittered grid of `cols × rows` intersections, `spacing` apart, from which a fraction
    /// `drop` of the edges is removed (keeping the graph connected).
    pub fn grid(
        cols: usize,
        rows: usize,
        spacing: f32,
        origin: [f32; 2],
        jitter: f32,
        drop: f32,
        rng: &mut impl Rng,
    ) -> RoadGraph {
        let mut nodes = Vec::with_capacity(cols * rows);
        for r in 0..rows {
            for c in 0..cols {
                let jx = rng.gen_range(-jitter..=jitter);
                let jy = rng.gen_range(-jitter..=jitter);
                nodes.push([
                    origin[0] + c as f32 * spacing + jx,
                    origin[1] + r as f32 * spacing + jy,
                ]);
            }
        }
        let mut edges = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let i = r * cols + c;
                if c + 1 < cols {
                    edges.push((i, i + 1));
                }
                if r + 1 < rows {
                    edges.push((i, i + cols));
                }
            }
        }
        let mut graph = RoadGraph::new(nodes, edges.clone());
        let mut order: Vec<usize> = (0..edges.len()).collect();
        order.shuffle(rng);
        let target = (edges.len() as f32 * drop) as usize;
        let mut removed = 0;
        for e in order {
            if removed >= target {
                break;
            }
            let mut kept = graph.edges.clone();
            kept.retain(|&x| x != edges[e]);
            let candidate = RoadGraph::new(graph.nodes.clone(), kept);
            if candidate.is_connected() && candidate.adjacency.iter().all(|a| a.len() >= 2) {
                graph = candidate;
                removed += 1;
            }
        }
        graph
    }

    /// The grid's nodes turned by `angle` about the centre of `extent`, keeping the nodes that
    /// stay at least `margin` inside it and the largest connected part of what remains.
    pub fn rotated_within(&self, angle: f32, extent: [f32; 2], margin: f32) -> RoadGraph {
        let centre = [extent[0] * 0.5, extent[1] * 0.5];
        let (c, s) = (angle.cos(), angle.sin());
        let turned: Vec<[f32; 2]> = self
            .nodes
            .iter()
            .map(|p| {
                let (dx, dy) = (p[0] - centre[0], p[1] - centre[1]);
                [centre[0] + c * dx - s * dy, centre[1] + s * dx + c * dy]
            })
            .collect();
        let inside = |p: &[f32; 2]| {
            p[0] >= margin
                && p[1] >= margin
                && p[0] <= extent[0] - margin
                && p[1] <= extent[1] - margin
        };
        let keep: Vec<bool> = turned.iter().map(inside).collect();
        let edges: Vec<(usize, usize)> = self
            .edges
            .iter()
            .copied()
            .filter(|&(a, b)| keep[a] && keep[b])
            .collect();
        let clipped = RoadGraph::new(turned, edges);
        // The largest connected part, renumbered.
        let mut best: Vec<usize> = vec![];
        let mut seen = vec![false; clipped.nodes.len()];
        for n in 0..clipped.nodes.len() {
            if seen[n] || !keep[n] {
                continue;
            }
            let part = clipped.shortest_path(n, usize::MAX);
            for &m in &part {
                seen[m] = true;
            }
            if part.len() > best.len() {
                best = part;
            }
        }
        best.sort_unstable();
        let index: std::collections::HashMap<usize, usize> =
            best.iter().enumerate().map(|(i, &n)| (n, i)).collect();
        RoadGraph::new(
            best.iter().map(|&n| clipped.nodes[n]).collect(),
            clipped
                .edges
                .iter()
                .filter_map(|(a, b)| Some((*index.get(a)?, *index.get(b)?)))
                .collect(),
        )
    }

    pub fn neighbours(&self, n: usize) -> &[usize] {
        &self.adjacency[n]
    }

    fn is_connected(&self) -> bool {
        self.shortest_path(0, usize::MAX).len() == self.nodes.len()
    }

    /// Breadth-first path from `from` to `to`; with `to` out of range, the list of reachable
    /// nodes instead.
    pub fn shortest_path(&self, from: usize, to: usize) -> Vec<usize> {
        let mut prev = vec![usize::MAX; self.nodes.len()];
        let mut seen = vec![false; self.nodes.len()];
        let mut queue = VecDeque::from([from]);
        seen[from] = true;
        let mut order = vec![];
        while let Some(n) = queue.pop_front() {
            order.push(n);
            if n == to {
                let mut path = vec![n];
                let mut c = n;
                while prev[c] != usize::MAX {
                    c = prev[c];
                    path.push(c);
                }
                path.reverse();
                return path;
            }
            for &m in &self.adjacency[n] {
                if !seen[m] {
                    seen[m] = true;
                    prev[m] = n;
                    queue.push_back(m);
                }
            }
        }
        order
    }

    /// A random walk of at least `length` metres that avoids U-turns and prefers unvisited
    /// nodes, starting at `start`.
    pub fn random_walk(&self, start: usize, length: f32, rng: &mut impl Rng) -> Vec<usize> {
        let mut walk = vec![start];
        let mut visits = vec![0u32; self.nodes.len()];
        visits[start] = 1;
        let mut travelled = 0.0;
        while travelled < length {
            let here = *walk.last().unwrap();
            let back = if walk.len() >= 2 {
                walk[walk.len() - 2]
            } else {
                usize::MAX
            };
            let options: Vec<usize> = self.adjacency[here]
                .iter()
                .copied()
                .filter(|&m| m != back || self.adjacency[here].len() == 1)
                .collect();
            let least = options.iter().map(|&m| visits[m]).min().unwrap();
            let fresh: Vec<usize> = options
                .iter()
                .copied()
                .filter(|&m| visits[m] == least)
                .collect();
            let next = *fresh.choose(rng).unwrap();
            travelled += dist(self.nodes[here], self.nodes[next]);
            visits[next] += 1;
            walk.push(next);
        }
        walk
    }

    pub fn polyline(&self, path: &[usize]) -> Vec<[f32; 2]> {
        path.iter().map(|&n| self.nodes[n]).collect()
    }
}

pub fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A polyline parameterised by arc length.
#[derive(Clone, Debug)]
pub struct Route {
    points: Vec<[f32; 2]>,
    cumulative: Vec<f32>,
}

impl Route {
    pub fn new(mut points: Vec<[f32; 2]>) -> Route {
        points.dedup_by(|a, b| dist(*a, *b) < 1e-3);
        let mut cumulative = vec![0.0];
        for w in points.windows(2) {
            cumulative.push(cumulative.last().unwrap() + dist(w[0], w[1]));
        }
        Route { points, cumulative }
    }

    pub fn length(&self) -> f32 {
        *self.cumulative.last().unwrap()
    }

    /// Position and heading (radians) at arc length `s`; corners are rounded over `±4 m` so the
    /// heading turns smoothly.
    pub fn at(&self, s: f32) -> ([f32; 2], f32) {
        let p = self.position(s);
        let a = self.position(s - 4.0);
        let b = self.position(s + 4.0);
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        let mid = [(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5];
        // Blend towards the chord midpoint near corners (cuts the corner a little, like a car).
        ([(p[0] + mid[0]) * 0.5, (p[1] + mid[1]) * 0.5], heading)
    }

    fn position(&self, s: f32) -> [f32; 2] {
        let s = s.clamp(0.0, self.length());
        let i = match self
            .cumulative
            .binary_search_by(|c| c.partial_cmp(&s).unwrap())
        {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let seg = self.cumulative[i + 1] - self.cumulative[i];
        let f = if seg > 0.0 {
            (s - self.cumulative[i]) / seg
        } else {
            0.0
        };
        let (a, b) = (self.points[i], self.points[i + 1]);
        [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn grid_stays_connected_and_walks_are_long_enough() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let g = RoadGraph::grid(5, 4, 80.0, [0.0, 0.0], 10.0, 0.2, &mut rng);
        assert!(g.is_connected());
        let walk = g.random_walk(0, 1000.0, &mut rng);
        let route = Route::new(g.polyline(&walk));
        assert!(route.length() >= 1000.0);
        let back = g.shortest_path(*walk.last().unwrap(), 0);
        assert_eq!(back.first(), walk.last());
        assert_eq!(*back.last().unwrap(), 0);
    }

    #[test]
    fn route_positions_follow_arc_length() {
        let r = Route::new(vec![[0.0, 0.0], [100.0, 0.0], [100.0, 50.0]]);
        assert_eq!(r.length(), 150.0);
        let (p, h) = r.at(50.0);
        assert!((p[0] - 50.0).abs() < 1e-4 && p[1].abs() < 1e-4 && h.abs() < 1e-4);
        let (p, h) = r.at(125.0);
        assert!((p[0] - 100.0).abs() < 1e-4 && (p[1] - 25.0).abs() < 1e-4);
        assert!((h - std::f32::consts::FRAC_PI_2).abs() < 1e-4);
    }
}
