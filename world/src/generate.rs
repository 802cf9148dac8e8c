//! Generated homes: a map of the paper's eight labelled places, laid out
//! anew for each seed, for training and testing on layouts the network has
//! never seen.
//!
//! A home is one of two plans, as homes are built:
//! - [`Plan::Corridor`]: a corridor across the home (or two crossing it),
//!   rooms on its sides with a door onto it, deeper rooms behind them that
//!   open into the room in front, and now and then a door between
//!   neighbours;
//! - [`Plan::Rooms`]: a grid of rooms of uneven sizes that open into each
//!   other, joined by a random spanning tree of doors (the `connect_all` of
//!   MiniGrid's room grids) and a few doors more.
//!
//! Each of the eight places ([`HOME_PLACES`]) then goes to a room of its
//! own where one is left: it covers the whole room, a patch of it, or one
//! cell (as home-21's `Water_Fountain` and `Charge` do); patches and cells
//! may sit in the corridor too. The start `A` is a free cell with no
//! label. Every free cell is reachable from every other, which
//! [`generate`] checks before it returns.
//!
//! The generator draws from its own SplitMix64 stream, so a seed gives the
//! same home on every machine and in every version of this crate's
//! dependencies: a layout's seed is its name.

use crate::map::{Cell, GridMap};

/// The smallest generated home's side.
pub const MIN_SIZE: usize = 17;
/// The largest generated home's side.
pub const MAX_SIZE: usize = 31;

/// The places of the paper's home (home-21's propositions), with the
/// letter each is drawn with.
pub const HOME_PLACES: [(char, &str); 8] = [
    ('K', "Kitchen"),
    ('W', "Water_Fountain"),
    ('D', "Dinning_Room"),
    ('B', "Bedroom"),
    ('L', "Living_Room"),
    ('C', "Charge"),
    ('U', "Laundry"),
    ('Y', "Baby_Room"),
];

/// How a generated home is laid out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Plan {
    /// Rooms around a corridor.
    Corridor,
    /// Rooms that open into each other.
    Rooms,
}

/// A home could not be generated as asked.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum GenerateError {
    /// The side is outside [`MIN_SIZE`]..=[`MAX_SIZE`].
    #[error("a generated home's size must be {MIN_SIZE} to {MAX_SIZE}, not {0}")]
    Size(usize),
}

/// A generated home: its plan, its text in the map format, and the map.
#[derive(Clone, Debug)]
pub struct Home {
    /// The seed it was generated from.
    pub seed: u64,
    /// Its plan.
    pub plan: Plan,
    /// The map file's text (legend, then grid).
    pub text: String,
    /// The parsed map.
    pub map: GridMap,
}

/// SplitMix64 (Steele et al., 2014): small, fast, and fixed forever. The
/// generator draws from it, and so do the runs that must give the same
/// draws on every machine and with any version of the dependencies.
#[derive(Clone, Debug)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// The next 64 bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n` > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    /// Uniform in `lo..=hi`.
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        debug_assert!(lo <= hi);
        lo + self.below(hi - lo + 1)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() <= p
    }

    /// Fisher–Yates.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            v.swap(i, self.range(0, i));
        }
    }
}

/// An axis-aligned block of cells: rows `r0..r1`, columns `c0..c1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    r0: usize,
    c0: usize,
    r1: usize,
    c1: usize,
}

impl Rect {
    fn cells(self) -> impl Iterator<Item = (usize, usize)> {
        (self.r0..self.r1).flat_map(move |r| (self.c0..self.c1).map(move |c| (r, c)))
    }

    fn height(self) -> usize {
        self.r1 - self.r0
    }

    fn width(self) -> usize {
        self.c1 - self.c0
    }
}

/// What a cell of the plan being drawn holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Tile {
    Wall,
    Free,
    /// A door: free, and kept free of labels so no place blocks a way in.
    Door,
    Place(u8),
}

/// The plan being drawn: tiles, and the rooms (and corridors) places may
/// go in.
struct Draft {
    size: usize,
    tiles: Vec<Tile>,
    rooms: Vec<Rect>,
    corridors: Vec<Rect>,
}

impl Draft {
    fn new(size: usize) -> Draft {
        Draft {
            size,
            tiles: vec![Tile::Wall; size * size],
            rooms: Vec::new(),
            corridors: Vec::new(),
        }
    }

    fn at(&mut self, r: usize, c: usize) -> &mut Tile {
        &mut self.tiles[r * self.size + c]
    }

    fn get(&self, r: usize, c: usize) -> Tile {
        self.tiles[r * self.size + c]
    }

    fn carve(&mut self, rect: Rect) {
        for (r, c) in rect.cells() {
            *self.at(r, c) = Tile::Free;
        }
    }

    /// A door of one or (sometimes) two cells in the wall between `a` and
    /// `b`, which must share a wall line; `false` when they do not.
    fn door(&mut self, rng: &mut SplitMix64, a: Rect, b: Rect) -> bool {
        let (r0, r1) = (a.r0.max(b.r0), a.r1.min(b.r1));
        let (c0, c1) = (a.c0.max(b.c0), a.c1.min(b.c1));
        let cells: Vec<(usize, usize)> = if a.r1 + 1 == b.r0 || b.r1 + 1 == a.r0 {
            // One above the other: the wall is a row.
            let wall = if a.r1 + 1 == b.r0 { a.r1 } else { b.r1 };
            (c0..c1).map(|c| (wall, c)).collect()
        } else if a.c1 + 1 == b.c0 || b.c1 + 1 == a.c0 {
            let wall = if a.c1 + 1 == b.c0 { a.c1 } else { b.c1 };
            (r0..r1).map(|r| (r, wall)).collect()
        } else {
            return false;
        };
        if cells.is_empty() {
            return false;
        }
        let i = rng.range(0, cells.len() - 1);
        let wide = cells.len() >= 4 && rng.chance(0.25);
        for &(r, c) in &cells[i.min(cells.len() - 1 - wide as usize)..][..1 + wide as usize] {
            *self.at(r, c) = Tile::Door;
        }
        true
    }
}

/// Cuts `lo..hi` into spans of `min..=max` cells with one wall cell
/// between neighbours; returns the spans as `(start, end)`.
fn split(
    rng: &mut SplitMix64,
    lo: usize,
    hi: usize,
    min: usize,
    max: usize,
) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut at = lo;
    while at < hi {
        let left = hi - at;
        // The rest fits one span, or cannot be split into two.
        if left <= max && (left < 2 * min + 1 || rng.chance(0.3)) {
            spans.push((at, hi));
            break;
        }
        // Leave room for at least one more span after this one.
        let most = max.min(left.saturating_sub(min + 1));
        let len = rng.range(min, most.max(min));
        spans.push((at, at + len));
        at += len + 1;
    }
    spans
}

/// Rooms around a corridor (or two crossing ones), drawn horizontally; the
/// caller may transpose the result.
fn corridor_plan(rng: &mut SplitMix64, size: usize) -> Draft {
    let mut d = Draft::new(size);
    let inner = size - 2;
    let width = rng.range(1, 3);
    // Rows of rooms above and below need three cells and a wall each.
    let row = rng.range(5, size - 5 - width);
    let hall = Rect {
        r0: row,
        c0: 1,
        r1: row + width,
        c1: size - 1,
    };
    d.carve(hall);
    d.corridors.push(hall);
    // A second corridor across the first, splitting the bands, sometimes.
    let cross = (inner >= 21 && rng.chance(0.4)).then(|| {
        let w = rng.range(1, 2);
        let col = rng.range(6, size - 6 - w);
        Rect {
            r0: 1,
            c0: col,
            r1: size - 1,
            c1: col + w,
        }
    });
    let bands = [
        (1, row - 1, row - 1),
        (row + width + 1, size - 1, row + width),
    ];
    for (top, bottom, wall_row) in bands {
        let column_spans: Vec<(usize, usize)> = match cross {
            Some(x) => [(1, x.c0 - 1), (x.c1 + 1, size - 1)]
                .into_iter()
                .flat_map(|(lo, hi)| split(rng, lo, hi, 3, 8))
                .collect(),
            None => split(rng, 1, size - 1, 3, 8),
        };
        for (c0, c1) in column_spans {
            // A deep band may hold a room behind the one on the corridor.
            let depth = bottom - top;
            let rows: Vec<(usize, usize)> = if depth >= 7 && rng.chance(0.5) {
                let cut = rng.range(top + 3, bottom - 4);
                vec![(top, cut), (cut + 1, bottom)]
            } else {
                vec![(top, bottom)]
            };
            // The room on the corridor is the one nearest its wall row.
            let mut rooms: Vec<Rect> = rows
                .iter()
                .map(|&(r0, r1)| Rect { r0, c0, r1, c1 })
                .collect();
            // Above the corridor, the last room touches it.
            if wall_row >= top {
                rooms.reverse();
            }
            for r in &rooms {
                d.carve(*r);
            }
            d.door(rng, rooms[0], hall);
            // Rooms beside the cross corridor open onto it too, mostly.
            if let Some(x) = cross {
                for r in &rooms {
                    if rng.chance(0.7) {
                        d.door(rng, *r, x);
                    }
                }
            }
            for pair in rooms.windows(2) {
                d.door(rng, pair[0], pair[1]);
            }
            d.rooms.extend(rooms);
        }
    }
    if let Some(x) = cross {
        d.carve(x);
        d.corridors.push(x);
    }
    // Now and then a door between side-by-side rooms.
    let rooms = d.rooms.clone();
    for (i, a) in rooms.iter().enumerate() {
        for b in &rooms[i + 1..] {
            if a.c1 + 1 == b.c0 && a.r0.max(b.r0) < a.r1.min(b.r1) && rng.chance(0.2) {
                d.door(rng, *a, *b);
            }
        }
    }
    d
}

/// A grid of rooms joined by a random spanning tree of doors, and a few
/// more.
fn rooms_plan(rng: &mut SplitMix64, size: usize) -> Draft {
    let mut d = Draft::new(size);
    let rows = split(rng, 1, size - 1, 3, 9);
    let cols = split(rng, 1, size - 1, 3, 9);
    let grid: Vec<Vec<Rect>> = rows
        .iter()
        .map(|&(r0, r1)| {
            cols.iter()
                .map(|&(c0, c1)| Rect { r0, c0, r1, c1 })
                .collect()
        })
        .collect();
    for rect in grid.iter().flatten() {
        d.carve(*rect);
    }
    let (h, w) = (rows.len(), cols.len());
    // Randomised Kruskal over the grid's neighbours: a tree first.
    let mut edges: Vec<((usize, usize), (usize, usize))> = Vec::new();
    for i in 0..h {
        for j in 0..w {
            if i + 1 < h {
                edges.push(((i, j), (i + 1, j)));
            }
            if j + 1 < w {
                edges.push(((i, j), (i, j + 1)));
            }
        }
    }
    rng.shuffle(&mut edges);
    let mut root: Vec<usize> = (0..h * w).collect();
    fn find(root: &mut [usize], mut x: usize) -> usize {
        while root[x] != x {
            root[x] = root[root[x]];
            x = root[x];
        }
        x
    }
    for &((i, j), (k, l)) in &edges {
        let (a, b) = (find(&mut root, i * w + j), find(&mut root, k * w + l));
        if a != b {
            root[a] = b;
            d.door(rng, grid[i][j], grid[k][l]);
        } else if rng.chance(0.2) {
            d.door(rng, grid[i][j], grid[k][l]);
        }
    }
    // Now and then two rooms become one.
    for row in &grid {
        for a in &row[..w - 1] {
            if rng.chance(0.1) {
                for r in a.r0..a.r1 {
                    *d.at(r, a.c1) = Tile::Free;
                }
            }
        }
    }
    d.rooms = grid.into_iter().flatten().collect();
    d
}

/// The free cells of `area` that a place may cover: free, no door, not
/// yet a place.
fn open(d: &Draft, area: Rect) -> bool {
    area.cells().all(|(r, c)| d.get(r, c) == Tile::Free)
}

/// Puts the eight places into the plan's rooms and corridors; `false`
/// when one found no space (the draft is then drawn again).
fn place(rng: &mut SplitMix64, d: &mut Draft) -> bool {
    let mut order: Vec<u8> = (0..HOME_PLACES.len() as u8).collect();
    rng.shuffle(&mut order);
    let mut rooms = d.rooms.clone();
    rng.shuffle(&mut rooms);
    let mut free_rooms = rooms.clone();
    for k in order {
        // 0: the whole room, 1: a patch of it, 2: one cell.
        let mut kind = match rng.range(0, 9) {
            0..=5 => 0,
            6..=7 => 1,
            _ => 2,
        };
        // One room is never covered whole, so the start has a cell.
        if kind == 0 && free_rooms.len() < 2 {
            kind = 1;
        }
        if kind == 0 {
            let room = free_rooms.pop().expect("a free room");
            for (r, c) in room.cells() {
                *d.at(r, c) = Tile::Place(k);
            }
            continue;
        }
        // A patch or a cell: in a room of its own if one is left, else in
        // any room or corridor with space.
        let hosts: Vec<Rect> = match free_rooms.pop() {
            Some(room) => vec![room],
            None => rooms.iter().chain(&d.corridors).copied().collect(),
        };
        let mut placed = false;
        for _ in 0..200 {
            let host = hosts[rng.range(0, hosts.len() - 1)];
            let (ph, pw) = if kind == 1 {
                (
                    rng.range(1, 3.min(host.height())),
                    rng.range(1, 3.min(host.width())),
                )
            } else {
                (1, 1)
            };
            let r0 = rng.range(host.r0, host.r1 - ph);
            let c0 = rng.range(host.c0, host.c1 - pw);
            let patch = Rect {
                r0,
                c0,
                r1: r0 + ph,
                c1: c0 + pw,
            };
            if open(d, patch) {
                for (r, c) in patch.cells() {
                    *d.at(r, c) = Tile::Place(k);
                }
                placed = true;
                break;
            }
        }
        if !placed {
            return false;
        }
    }
    true
}

/// Whether every free cell is reachable from every other.
fn connected(d: &Draft) -> bool {
    let n = d.size;
    let free = |i: usize| d.tiles[i] != Tile::Wall;
    let Some(first) = (0..n * n).find(|&i| free(i)) else {
        return false;
    };
    let mut seen = vec![false; n * n];
    let mut stack = vec![first];
    seen[first] = true;
    let mut count = 1;
    while let Some(i) = stack.pop() {
        let (r, c) = (i / n, i % n);
        for (dr, dc) in [(-1isize, 0isize), (0, 1), (1, 0), (0, -1)] {
            let (rr, cc) = (r as isize + dr, c as isize + dc);
            if rr < 0 || cc < 0 || rr >= n as isize || cc >= n as isize {
                continue;
            }
            let j = rr as usize * n + cc as usize;
            if free(j) && !seen[j] {
                seen[j] = true;
                count += 1;
                stack.push(j);
            }
        }
    }
    count == (0..n * n).filter(|&i| free(i)).count()
}

/// The home of `seed`, of side `size` (drawn from the seed when `None`).
pub fn generate(seed: u64, size: Option<usize>) -> Result<Home, GenerateError> {
    if let Some(s) = size
        && !(MIN_SIZE..=MAX_SIZE).contains(&s)
    {
        return Err(GenerateError::Size(s));
    }
    let mut rng = SplitMix64(seed ^ 0x6d71_6d74_686f_6d65);
    let size = size.unwrap_or_else(|| rng.range(MIN_SIZE, MAX_SIZE));
    // A draft that fails its checks is drawn again from the same stream,
    // so the result still depends on the seed alone.
    loop {
        let plan = if rng.chance(0.5) {
            Plan::Corridor
        } else {
            Plan::Rooms
        };
        let mut d = match plan {
            Plan::Corridor => corridor_plan(&mut rng, size),
            Plan::Rooms => rooms_plan(&mut rng, size),
        };
        if plan == Plan::Corridor && rng.chance(0.5) {
            transpose(&mut d);
        }
        let placed = place(&mut rng, &mut d);
        let starts: Vec<usize> = (0..d.tiles.len())
            .filter(|&i| d.tiles[i] == Tile::Free)
            .collect();
        if !placed || starts.is_empty() || !connected(&d) {
            continue;
        }
        let start = starts[rng.range(0, starts.len() - 1)];
        let text = write(&d, start, seed, plan);
        let map = GridMap::parse(&format!("generated home {seed}"), &text)
            .expect("a generated home is a valid map");
        return Ok(Home {
            seed,
            plan,
            text,
            map,
        });
    }
}

fn transpose(d: &mut Draft) {
    let n = d.size;
    let old = d.tiles.clone();
    for r in 0..n {
        for c in 0..n {
            d.tiles[r * n + c] = old[c * n + r];
        }
    }
    let flip = |x: &Rect| Rect {
        r0: x.c0,
        c0: x.r0,
        r1: x.c1,
        c1: x.r1,
    };
    d.rooms = d.rooms.iter().map(flip).collect();
    d.corridors = d.corridors.iter().map(flip).collect();
}

/// The map file of a draft.
fn write(d: &Draft, start: usize, seed: u64, plan: Plan) -> String {
    let kind = match plan {
        Plan::Corridor => "rooms around a corridor",
        Plan::Rooms => "rooms that open into each other",
    };
    let mut text = format!(
        "# generated home, seed {seed}: {n}x{n}, {kind}\n",
        n = d.size
    );
    for (letter, name) in HOME_PLACES {
        text += &format!("{letter} = {name}\n");
    }
    text.push('\n');
    for r in 0..d.size {
        for c in 0..d.size {
            let i = r * d.size + c;
            text.push(match d.tiles[i] {
                _ if i == start => 'A',
                Tile::Wall => 'X',
                Tile::Free | Tile::Door => '.',
                Tile::Place(k) => HOME_PLACES[k as usize].0,
            });
        }
        text.push('\n');
    }
    text
}

/// Whether two maps are the same grid with the same labels.
pub fn same_layout(a: &GridMap, b: &GridMap) -> bool {
    a.width() == b.width()
        && a.height() == b.height()
        && (0..a.height() as isize).all(|r| {
            (0..a.width() as isize).all(|c| match (a.cell(r, c), b.cell(r, c)) {
                (Cell::Wall, Cell::Wall) => true,
                (Cell::Free(x), Cell::Free(y)) => {
                    x.map(|k| &a.props()[k as usize]) == y.map(|k| &b.props()[k as usize])
                }
                _ => false,
            })
        })
        && a.start() == b.start()
}
