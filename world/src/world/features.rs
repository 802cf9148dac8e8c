//! The observation features of every cell, one function per kind
//! (`Features`): what the agent senses (`sensor`), the privileged
//! planner's distances and per-move values (`planner`), and LPOPL's
//! distances to every object (`lpopl`).

use super::{COMPASS_BLOCK, COMPASS_RANGE, PROP_BLOCK, World, WorldConfig, write_moves};
use crate::NUM_ACTIONS;
use crate::map::{Cell, GridMap};

impl World {
    /// `planner` features: the walls of the window, then per proposition
    /// γ^d to its nearest cell and the move values, then (with routes) the
    /// two-goal route values of every pair.
    pub(super) fn planner_features(&mut self, map: &GridMap, cfg: &WorldConfig) {
        let n = self.pos.len();
        let r = cfg.window as isize;
        let gamma = cfg.gamma as f32;
        let window = ((2 * r + 1) * (2 * r + 1) - 1) as usize;
        let p = self.props.len();
        let routes = window + PROP_BLOCK * p;
        self.dim = routes + if cfg.routes { p * p * NUM_ACTIONS } else { 0 };
        self.move_offset = Some(window);
        self.route_offset = cfg.routes.then_some(routes);
        self.features = vec![0.0; n * self.dim];
        // The cells carrying each feature proposition.
        let carriers: Vec<Vec<u32>> = self
            .props
            .iter()
            .map(|p| {
                let k = map.props().iter().position(|q| q == p);
                (0..n as u32)
                    .filter(|&c| {
                        let (row, col) = self.rc(c);
                        k.is_some() && map.cell(row, col) == Cell::Free(k.map(|k| k as u8))
                    })
                    .collect()
            })
            .collect();
        let dists: Vec<Vec<u32>> = carriers
            .iter()
            .map(|cells| self.distances(|c| cells.binary_search(&c).is_ok()))
            .collect();
        for c in 0..n {
            let (row, col) = self.rc(c as u32);
            let f = &mut self.features[c * self.dim..(c + 1) * self.dim];
            let mut w = 0;
            for dr in -r..=r {
                for dc in -r..=r {
                    if (dr, dc) == (0, 0) {
                        continue;
                    }
                    f[w] = (map.cell(row + dr, col + dc) == Cell::Wall) as u8 as f32;
                    w += 1;
                }
            }
            for (k, d) in dists.iter().enumerate() {
                let base = window + PROP_BLOCK * k;
                if d[c] == u32::MAX {
                    continue;
                }
                f[base] = gamma.powi(d[c] as i32);
                write_moves(
                    &self.moves[c],
                    d,
                    gamma,
                    &mut f[base + 1..base + PROP_BLOCK],
                );
            }
        }
        self.carriers = carriers.clone();
        if cfg.routes {
            for (k, via) in carriers.iter().enumerate() {
                for (j, to) in dists.iter().enumerate() {
                    let r = self.route_distances(via, to);
                    let base = routes + (k * p + j) * NUM_ACTIONS;
                    for c in 0..n {
                        let out = &mut self.features[c * self.dim + base..][..NUM_ACTIONS];
                        write_moves(&self.moves[c], &r, gamma, out);
                    }
                }
            }
        }
    }

    /// `sensor` features: the window's walls and each proposition's
    /// channel in it, then a compass to each proposition's nearest cell.
    pub(super) fn sensor_features(&mut self, map: &GridMap, cfg: &WorldConfig) {
        let n = self.pos.len();
        let r = cfg.window as isize;
        let side = (2 * r + 1) as usize;
        let window = side * side;
        let p = self.props.len();
        let compass = window * (1 + p);
        self.dim = compass + COMPASS_BLOCK * p;
        self.sensor_window = Some(window);
        self.features = vec![0.0; n * self.dim];
        // Where each feature proposition is on the map, by (row,
        // column): the sensor's beacons.
        let kinds: Vec<Option<u8>> = self
            .props
            .iter()
            .map(|q| map.props().iter().position(|m| m == q).map(|k| k as u8))
            .collect();
        let beacons: Vec<Vec<(isize, isize)>> = kinds
            .iter()
            .map(|&k| {
                (0..n as u32)
                    .map(|c| self.rc(c))
                    .filter(|&(row, col)| k.is_some() && map.cell(row, col) == Cell::Free(k))
                    .collect()
            })
            .collect();
        for c in 0..n {
            let (row, col) = self.rc(c as u32);
            let f = &mut self.features[c * self.dim..(c + 1) * self.dim];
            for (w, (dr, dc)) in (-r..=r)
                .flat_map(|dr| (-r..=r).map(move |dc| (dr, dc)))
                .enumerate()
            {
                match map.cell(row + dr, col + dc) {
                    Cell::Wall => f[w] = 1.0,
                    Cell::Free(Some(k)) => {
                        for (j, &kind) in kinds.iter().enumerate() {
                            if kind == Some(k) {
                                f[window * (1 + j) + w] = 1.0;
                            }
                        }
                    }
                    Cell::Free(None) => {}
                }
            }
            for (j, cells) in beacons.iter().enumerate() {
                let nearest = cells
                    .iter()
                    .map(|&(br, bc)| (br - row, bc - col))
                    .min_by_key(|&(dr, dc)| (dr * dr + dc * dc, dr, dc));
                if let Some((dr, dc)) = nearest {
                    let out = &mut f[compass + COMPASS_BLOCK * j..][..COMPASS_BLOCK];
                    out[0] = (dc as f32 / COMPASS_RANGE).clamp(-1.0, 1.0);
                    out[1] = (dr as f32 / COMPASS_RANGE).clamp(-1.0, 1.0);
                    out[2] = 1.0;
                }
            }
        }
    }

    /// `lpopl` features: the Manhattan distance to every object.
    pub(super) fn lpopl_features(&mut self, map: &GridMap) {
        let n = self.pos.len();
        let objects: Vec<(isize, isize)> = self
            .pos
            .iter()
            .map(|&p| {
                (
                    (p as usize / self.width) as isize,
                    (p as usize % self.width) as isize,
                )
            })
            .filter(|&(row, col)| matches!(map.cell(row, col), Cell::Free(Some(_))))
            .collect();
        self.dim = objects.len();
        self.features = vec![0.0; n * self.dim];
        for c in 0..n {
            let (row, col) = self.rc(c as u32);
            for (j, &(orow, ocol)) in objects.iter().enumerate() {
                self.features[c * self.dim + j] = ((row - orow).abs() + (col - ocol).abs()) as f32;
            }
        }
    }
}
