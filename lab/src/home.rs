//! The paper's home world, embedded, so that `mqmt train` and the studies
//! need no files: the 21×21 training home, the 25×25 home the default job
//! adapts on, and the sequential and interleaving suites' training and
//! unseen tasks.

/// The training home (21×21).
pub const HOME_21: &str = include_str!("../../maps/home-21.map");
/// The larger home (25×25), where the default job adapts.
pub const HOME_25: &str = include_str!("../../maps/home-25.map");
/// The sequential suite's training tasks.
pub const SEQUENTIAL_TRAIN: &str = include_str!("../../tasks/home-sequential-train.ltl");
/// The sequential suite's unseen tasks.
pub const SEQUENTIAL_UNSEEN: &str = include_str!("../../tasks/home-sequential-unseen.ltl");
/// The interleaving suite's training tasks.
pub const INTERLEAVING_TRAIN: &str = include_str!("../../tasks/home-interleaving-train.ltl");
/// The interleaving suite's unseen tasks.
pub const INTERLEAVING_UNSEEN: &str = include_str!("../../tasks/home-interleaving-unseen.ltl");

/// The default job's world: home-21 and the sequential suite's training
/// tasks, named as embedded.
pub fn training_world() -> (world::GridMap, ltl::Arena, ltl::TaskSet) {
    let map = world::GridMap::parse("home-21.map (embedded)", HOME_21)
        .expect("the embedded home-21 map parses");
    let mut arena = ltl::Arena::new();
    let tasks = ltl::TaskSet::parse(
        &mut arena,
        "home-sequential-train.ltl (embedded)",
        SEQUENTIAL_TRAIN,
    )
    .expect("the embedded training tasks parse");
    (map, arena, tasks)
}

/// The default job (`mqmt train` with no files): train on home-21's
/// sequential tasks, adapt on home-25 to the unseen ones.
pub fn default_job() -> mqmt_proto::v1::JobSpec {
    mqmt_proto::v1::JobSpec {
        name: "home-sequential".into(),
        map_name: "home-21.map (embedded)".into(),
        map_text: HOME_21.into(),
        tasks_name: "home-sequential-train.ltl (embedded)".into(),
        tasks_text: SEQUENTIAL_TRAIN.into(),
        adapt_map_name: "home-25.map (embedded)".into(),
        adapt_map_text: HOME_25.into(),
        adapt_tasks_name: "home-sequential-unseen.ltl (embedded)".into(),
        adapt_tasks_text: SEQUENTIAL_UNSEEN.into(),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_embedded_world_parses_and_every_task_can_be_finished() {
        let (map, arena, tasks) = super::training_world();
        assert_eq!((map.width(), map.height()), (21, 21));
        job::validate(&super::default_job()).unwrap();
        assert_eq!(tasks.len(), 12, "{}", arena.props().count());
    }
}
