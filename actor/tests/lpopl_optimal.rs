//! The exact optimum against LPOPL's published optimal step counts: 10
//! craft maps × 2 suites × 10 tasks = 200 numbers from an independent
//! implementation.

use actor::{GridMap, World, WorldConfig, feature_props, optimum};
use ltl::{Arena, TaskSet};

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../data/lpopl-craft");

#[test]
fn all_200_published_optimal_step_counts() {
    let published: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{DIR}/optimal_steps.json")).unwrap(),
    )
    .unwrap();
    let mut checked = 0;
    let mut wrong = Vec::new();
    for m in 0..10 {
        let path = format!("{DIR}/maps/map_{m}.txt");
        let map = GridMap::parse(&path, &std::fs::read_to_string(&path).unwrap()).unwrap();
        for suite in ["sequence", "interleaving"] {
            let mut arena = Arena::new();
            let text = std::fs::read_to_string(format!("{DIR}/{suite}.ltl")).unwrap();
            let set = TaskSet::parse(&mut arena, suite, &text).unwrap();
            let tasks = set.formulas();
            let props = feature_props(&map, &arena, &tasks);
            let world =
                World::new(&map, &mut arena, &tasks, &props, &WorldConfig::default()).unwrap();
            let want = published[format!("map_{m}")][suite].as_array().unwrap();
            assert_eq!(want.len(), 10);
            for (i, want) in want.iter().enumerate() {
                let got = optimum(&world, i, world.start()).map(|o| o.steps);
                if got != Some(want.as_u64().unwrap() as usize) {
                    wrong.push(format!(
                        "map_{m} {suite} {}: got {got:?}, published {want}",
                        set.tasks[i].name
                    ));
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 200);
    assert!(
        wrong.is_empty(),
        "{} of 200 differ:\n{}",
        wrong.len(),
        wrong.join("\n")
    );
}
