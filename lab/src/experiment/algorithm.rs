//! The ten algorithms of a study, each defined by what it changes of the
//! shared settings ([`Algorithm::configs`]): everything else is MQMT's.

use job::{AdaptConfig, EncodingKind, Relabel, TrainConfig};
use net::Head;

/// The algorithms, as `--algorithms` takes them.
pub const ALGORITHMS: [&str; 10] = [
    "mqmt",
    "lpopl-rs",
    "lpopl-rs-context",
    "mqmt-no-shaping",
    "dqn",
    "mql",
    "e-ldgba",
    "hrl-l",
    "gnn-prog",
    "untrained",
];

/// One algorithm of the comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Algorithm {
    /// MQMT: simultaneous sub-task updates with shaping, the GRU context,
    /// and eq. 6's propensity-weighted, proximal adaptation.
    Mqmt,
    /// LPOPL with reward shaping: simultaneous sub-task learning, no
    /// context, plain fine-tuning on the new data.
    LpoplRs,
    /// LPOPL_RS with the GRU context, plain fine-tuning.
    LpoplRsContext,
    /// MQMT without shaping (the base reward only).
    MqmtNoShaping,
    /// One DQN per task on the product of the observation with the task's
    /// progression state (a one-hot of it), the base reward, learning only
    /// from the acted-on state (LPOPL's dqn-l), every schedule scaled to
    /// its own share of the steps; a new task gets a new network.
    Dqn,
    /// Meta-Q-Learning: one context-conditioned Q for every task, told the
    /// progressed formula (so that the task's state is observed), the base
    /// reward, learning only from the acted-on task, no sharing between
    /// sub-tasks; MQL's propensity-weighted adaptation.
    Mql,
    /// Automaton-based RL on the product with each task's automaton (for
    /// co-safe tasks the progression DFA): one network per task as `dqn`,
    /// but every transition updates all of that task's automaton states
    /// (their rewards read off the automaton), with no sharing across
    /// tasks.
    ELdgba,
    /// LPOPL's hierarchical baseline: an option per proposition ("reach
    /// p", learned together on the base reward) and per task a tabular
    /// meta-controller that picks the next option the automaton allows
    /// ([`learner::hrl`]); myopic. Its options are fine-tuned, and new
    /// meta-controllers learned, on new tasks.
    HrlL,
    /// LTL2Action's GNN_prog: the task is the progressed formula's syntax
    /// tree, embedded by a graph network pre-trained in LTLBootcamp
    /// ([`learner::pretrain`]) in place of the gains encoding, under the same
    /// FiLM network; the base reward, learning only from the acted-on
    /// task, no context; plain fine-tuning on new tasks.
    GnnProg,
    /// MQMT's network as initialised, never updated: what the
    /// architecture's prior scores alone (a reference, not a method).
    Untrained,
}

impl Algorithm {
    /// Reads an algorithm's name.
    pub fn parse(name: &str) -> Result<Algorithm, String> {
        Ok(match name {
            "mqmt" => Algorithm::Mqmt,
            "lpopl-rs" => Algorithm::LpoplRs,
            "lpopl-rs-context" => Algorithm::LpoplRsContext,
            "mqmt-no-shaping" => Algorithm::MqmtNoShaping,
            "dqn" => Algorithm::Dqn,
            "mql" => Algorithm::Mql,
            "e-ldgba" => Algorithm::ELdgba,
            "hrl-l" => Algorithm::HrlL,
            "gnn-prog" => Algorithm::GnnProg,
            "untrained" => Algorithm::Untrained,
            other => {
                return Err(format!(
                    "unknown algorithm '{other}': use some of {}",
                    ALGORITHMS.join(", ")
                ));
            }
        })
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        ALGORITHMS[self as usize]
    }

    /// Whether each task gets its own network.
    pub fn per_task(self) -> bool {
        matches!(self, Algorithm::Dqn | Algorithm::ELdgba)
    }

    /// The settings it trains and adapts with, from the study's.
    pub fn configs(self, train: &TrainConfig, adapt: &AdaptConfig) -> (TrainConfig, AdaptConfig) {
        let (mut t, mut a) = (train.clone(), adapt.clone());
        let plain_fine_tuning = |a: &mut AdaptConfig| {
            a.meta_batch = 0;
            a.eta_scale = 0.0;
        };
        match self {
            Algorithm::Mqmt => {}
            Algorithm::Untrained => {
                // One step to test after, no update in either phase.
                t.learning_starts = u64::MAX;
                a.learning_starts = u64::MAX;
            }
            Algorithm::LpoplRs => {
                t.learner.model.context_len = 0;
                plain_fine_tuning(&mut a);
            }
            Algorithm::LpoplRsContext => plain_fine_tuning(&mut a),
            Algorithm::MqmtNoShaping => t.shaping = false,
            Algorithm::Dqn => {
                t.shaping = false;
                t.encoding = EncodingKind::OneHot;
                t.learner.relabel = Relabel::Acting;
                t.learner.model.context_len = 0;
                ungated(&mut t);
            }
            Algorithm::Mql => {
                t.shaping = false;
                t.learner.relabel = Relabel::Acting;
                ungated(&mut t);
            }
            Algorithm::HrlL => {
                t.shaping = false;
                t.learner.relabel = Relabel::All;
                t.learner.model.context_len = 0;
                ungated(&mut t);
                plain_fine_tuning(&mut a);
            }
            Algorithm::GnnProg => {
                t.shaping = false;
                t.encoding = EncodingKind::Graph;
                t.learner.relabel = Relabel::Acting;
                t.learner.model.context_len = 0;
                t.learner.model.head = Head::Film;
                t.learner.model.gnn.get_or_insert_with(Default::default);
                plain_fine_tuning(&mut a);
            }
            Algorithm::ELdgba => {
                t.shaping = false;
                t.encoding = EncodingKind::OneHot;
                t.learner.relabel = Relabel::All;
                t.learner.model.context_len = 0;
                ungated(&mut t);
            }
        }
        (t, a)
    }
}

/// The gated head reads the LTL decomposition's gains (which goals move a
/// sub-task), a structure the DQN and MQL baselines do not have: under it
/// they get the plain head. The FiLM head only reads their encoding, so it
/// stays.
fn ungated(t: &mut TrainConfig) {
    if t.learner.model.head == Head::Gated {
        t.learner.model.head = Head::Plain;
    }
}
