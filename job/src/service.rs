//! How the service's processes run a job ([`ServiceConfig`], `[service]`
//! in a job's TOML).

use serde::{Deserialize, Serialize};

/// How the service's processes run a job: knobs of its roles that belong
/// to the job, so that every host runs it alike. A role's flag of the
/// same name overrides one for that process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// The learner broadcasts the weights every this many updates.
    /// Default 25.
    pub publish_every: u64,
    /// Batches the learner may fall behind a replay shard before its
    /// actors wait. Default 32.
    pub max_lead: u64,
    /// Ape-X's exponent: actor i of N explores with ε^(1 + α i / (N − 1)),
    /// from the schedule's ε down to ε^(1+α). Default 1 (ε 0.3 to 0.09 at
    /// the end of the schedule); Ape-X's 7 is for its base of 0.4 and
    /// hundreds of actors, and leaves two actors one greedy.
    pub apex_alpha: f64,
    /// What an actor does when its shard's queue is full: `block` (wait)
    /// or `drop` (drop the batch). Default `block`.
    pub backpressure: replay::shm::Backpressure,
    /// The learner fails when no replay shard has been reachable for this
    /// many seconds. Default 300.
    pub shard_timeout_secs: u64,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            publish_every: 25,
            max_lead: 32,
            apex_alpha: 1.0,
            backpressure: replay::shm::Backpressure::Block,
            shard_timeout_secs: 300,
        }
    }
}
