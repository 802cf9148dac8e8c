//! The home generator's promises, over many seeds: every home parses, is
//! connected, carries the eight places and a free start, is the same for
//! the same seed, differs from the paper's homes, and every home task has
//! an optimum on it.

use world::generate::{MAX_SIZE, MIN_SIZE, same_layout};
use world::{
    Cell, GridMap, HOME_PLACES, Plan, World, WorldConfig, feature_props, generate, optimum,
};

fn free_cells_connected(map: &GridMap) -> bool {
    let (h, w) = (map.height() as isize, map.width() as isize);
    let free = |r: isize, c: isize| map.cell(r, c) != Cell::Wall;
    let (sr, sc) = map.start();
    let mut seen = vec![false; (h * w) as usize];
    let mut stack = vec![(sr as isize, sc as isize)];
    seen[sr * w as usize + sc] = true;
    let mut count = 1;
    while let Some((r, c)) = stack.pop() {
        for (dr, dc) in [(-1, 0), (0, 1), (1, 0), (0, -1)] {
            let (rr, cc) = (r + dr, c + dc);
            if free(rr, cc) && !seen[(rr * w + cc) as usize] {
                seen[(rr * w + cc) as usize] = true;
                count += 1;
                stack.push((rr, cc));
            }
        }
    }
    let total = (0..h)
        .flat_map(|r| (0..w).map(move |c| (r, c)))
        .filter(|&(r, c)| free(r, c))
        .count();
    count == total
}

#[test]
fn ten_thousand_seeds_give_valid_connected_homes() {
    let mut plans = [0usize; 2];
    let mut sizes = std::collections::BTreeSet::new();
    let mut single_cells = 0;
    for seed in 0..10_000u64 {
        let home = generate(seed, None).unwrap();
        // It is a map file: the text parses back to the same map.
        let map = GridMap::parse("home.map", &home.text).unwrap();
        assert_eq!(map, home.map, "seed {seed}");
        let n = map.width();
        assert_eq!(map.height(), n);
        assert!((MIN_SIZE..=MAX_SIZE).contains(&n), "seed {seed}: size {n}");
        sizes.insert(n);
        assert!(free_cells_connected(&map), "seed {seed}:\n{}", home.text);
        let (sr, sc) = map.start();
        assert_eq!(map.cell(sr as isize, sc as isize), Cell::Free(None));
        let props: Vec<&str> = map.props().iter().map(String::as_str).collect();
        for (_, place) in HOME_PLACES {
            assert!(props.contains(&place), "seed {seed} lacks {place}");
        }
        let counts: Vec<usize> = (0..props.len())
            .map(|k| {
                (0..n as isize)
                    .flat_map(|r| (0..n as isize).map(move |c| (r, c)))
                    .filter(|&(r, c)| map.cell(r, c) == Cell::Free(Some(k as u8)))
                    .count()
            })
            .collect();
        assert!(counts.iter().all(|&k| k > 0), "seed {seed}: {counts:?}");
        single_cells += counts.iter().filter(|&&k| k == 1).count();
        plans[(home.plan == Plan::Rooms) as usize] += 1;
    }
    assert_eq!(sizes.len(), MAX_SIZE - MIN_SIZE + 1, "every size occurs");
    assert!(
        plans.iter().all(|&p| p > 3_000),
        "both plans occur: {plans:?}"
    );
    assert!(single_cells > 1_000, "places of one cell occur");
}

#[test]
fn a_seed_gives_the_same_home_and_seeds_differ() {
    let a = generate(7, Some(23)).unwrap();
    let b = generate(7, Some(23)).unwrap();
    assert_eq!(a.text, b.text);
    assert_ne!(a.text, generate(8, Some(23)).unwrap().text);
    assert_ne!(a.text, generate(7, Some(25)).unwrap().text);
    // Fixed forever: a layout's seed is its name, in checkpoints and
    // replay records, so this digest may never change.
    let digest = a
        .text
        .bytes()
        .fold(0u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    assert_eq!(digest, GOLDEN, "seed 7's home changed:\n{}", a.text);
}

const GOLDEN: u64 = 8_608_180_917_392_501_161;

#[test]
fn sizes_outside_the_range_are_refused() {
    assert!(generate(0, Some(MIN_SIZE - 1)).is_err());
    assert!(generate(0, Some(MAX_SIZE + 1)).is_err());
    assert!(generate(0, Some(MIN_SIZE)).is_ok());
}

fn repo_file(path: &str) -> String {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    std::fs::read_to_string(root.join(path)).unwrap()
}

#[test]
fn no_generated_home_is_a_paper_home() {
    let paper =
        ["maps/home-21.map", "maps/home-25.map"].map(|p| GridMap::parse(p, &repo_file(p)).unwrap());
    for seed in 0..10_000u64 {
        let size = [21, 25][seed as usize % 2];
        let home = generate(seed, Some(size)).unwrap();
        for p in &paper {
            assert!(!same_layout(&home.map, p), "seed {seed}");
        }
    }
    assert!(same_layout(&paper[0], &paper[0].clone()));
}

#[test]
fn every_home_task_has_an_optimum_on_every_home() {
    let mut arena = ltl::Arena::new();
    let mut tasks = Vec::new();
    for file in [
        "home-sequential-train",
        "home-sequential-unseen",
        "home-interleaving-train",
        "home-interleaving-unseen",
    ] {
        let path = format!("tasks/{file}.ltl");
        let set = ltl::TaskSet::parse(&mut arena, &path, &repo_file(&path)).unwrap();
        tasks.extend(set.formulas());
    }
    for seed in 0..1_000u64 {
        let home = generate(seed, None).unwrap();
        let props = feature_props(&home.map, &arena, &tasks);
        let world = World::new(
            &home.map,
            &mut arena,
            &tasks,
            &props,
            &WorldConfig::default(),
        )
        .unwrap();
        for t in 0..tasks.len() {
            assert!(
                optimum(&world, t, world.start()).is_some(),
                "seed {seed}, task {t}"
            );
        }
    }
}
