//! Managed (lifecycle) nodes without DDS: the ROS 2 default state machine
//! of `rcl_lifecycle` (states, transitions, ids and labels exactly as
//! `lifecycle_msgs` and rclcpp_lifecycle have them) and [`Managed`], which
//! runs a node's configure step through it. The inference and policy nodes
//! both use it; `managed` serves it over the standard lifecycle services.
//!
//! What each transition does here:
//! - configure: runs the node's configure function (loads and checks the
//!   models); on failure the node stays unconfigured and the reason is kept
//!   for the log, the service answer and the diagnostics;
//! - activate / deactivate: the node answers (publishes) only while active;
//! - cleanup: drops the configured core (models unloaded);
//! - shutdown (from any primary state): drops the core, goes to finalized.
//!
//! None of our callbacks raises an error, so `errorprocessing` is listed in
//! the graph (as rcl does) but never entered.

use lkmrl_msgs::{State, Transition, TransitionDescription, TransitionEvent};
use std::path::PathBuf;

/// A state of the default lifecycle state machine (`lifecycle_msgs/msg/State`
/// ids and rcl labels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StateId {
    Unknown,
    Unconfigured,
    Inactive,
    Active,
    Finalized,
    Configuring,
    CleaningUp,
    ShuttingDown,
    Activating,
    Deactivating,
    ErrorProcessing,
}

impl StateId {
    /// Every state, in rcl's registration order (what `get_available_states`
    /// answers).
    pub const ALL: [StateId; 11] = [
        StateId::Unknown,
        StateId::Unconfigured,
        StateId::Inactive,
        StateId::Active,
        StateId::Finalized,
        StateId::Configuring,
        StateId::CleaningUp,
        StateId::ShuttingDown,
        StateId::Activating,
        StateId::Deactivating,
        StateId::ErrorProcessing,
    ];

    pub fn id(self) -> u8 {
        match self {
            StateId::Unknown => State::PRIMARY_STATE_UNKNOWN,
            StateId::Unconfigured => State::PRIMARY_STATE_UNCONFIGURED,
            StateId::Inactive => State::PRIMARY_STATE_INACTIVE,
            StateId::Active => State::PRIMARY_STATE_ACTIVE,
            StateId::Finalized => State::PRIMARY_STATE_FINALIZED,
            StateId::Configuring => State::TRANSITION_STATE_CONFIGURING,
            StateId::CleaningUp => State::TRANSITION_STATE_CLEANINGUP,
            StateId::ShuttingDown => State::TRANSITION_STATE_SHUTTINGDOWN,
            StateId::Activating => State::TRANSITION_STATE_ACTIVATING,
            StateId::Deactivating => State::TRANSITION_STATE_DEACTIVATING,
            StateId::ErrorProcessing => State::TRANSITION_STATE_ERRORPROCESSING,
        }
    }

    /// rcl's label (`unconfigured`, `cleaningup`, ...).
    pub fn label(self) -> &'static str {
        match self {
            StateId::Unknown => "unknown",
            StateId::Unconfigured => "unconfigured",
            StateId::Inactive => "inactive",
            StateId::Active => "active",
            StateId::Finalized => "finalized",
            StateId::Configuring => "configuring",
            StateId::CleaningUp => "cleaningup",
            StateId::ShuttingDown => "shuttingdown",
            StateId::Activating => "activating",
            StateId::Deactivating => "deactivating",
            StateId::ErrorProcessing => "errorprocessing",
        }
    }

    pub fn msg(self) -> State {
        State {
            id: self.id(),
            label: self.label().to_string(),
        }
    }
}

/// One edge of the state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransitionDef {
    pub id: u8,
    pub label: &'static str,
    pub start: StateId,
    pub goal: StateId,
}

impl TransitionDef {
    pub fn msg(&self) -> Transition {
        Transition {
            id: self.id,
            label: self.label.to_string(),
        }
    }

    pub fn description(&self) -> TransitionDescription {
        TransitionDescription {
            transition: self.msg(),
            start_state: self.start.msg(),
            goal_state: self.goal.msg(),
        }
    }
}

const fn edge(id: u8, label: &'static str, start: StateId, goal: StateId) -> TransitionDef {
    TransitionDef {
        id,
        label,
        start,
        goal,
    }
}

const SUCCESS: &str = "transition_success";
const FAILURE: &str = "transition_failure";
const ERROR: &str = "transition_error";

/// The default state machine, in rcl's registration order (what
/// `get_transition_graph` answers; a state's available transitions are its
/// edges in this order).
pub const GRAPH: [TransitionDef; 25] = {
    use StateId::*;
    type T = Transition;
    [
        edge(
            T::TRANSITION_CONFIGURE,
            "configure",
            Unconfigured,
            Configuring,
        ),
        edge(
            T::TRANSITION_ON_CONFIGURE_SUCCESS,
            SUCCESS,
            Configuring,
            Inactive,
        ),
        edge(
            T::TRANSITION_ON_CONFIGURE_FAILURE,
            FAILURE,
            Configuring,
            Unconfigured,
        ),
        edge(
            T::TRANSITION_ON_CONFIGURE_ERROR,
            ERROR,
            Configuring,
            ErrorProcessing,
        ),
        edge(T::TRANSITION_CLEANUP, "cleanup", Inactive, CleaningUp),
        edge(
            T::TRANSITION_ON_CLEANUP_SUCCESS,
            SUCCESS,
            CleaningUp,
            Unconfigured,
        ),
        edge(
            T::TRANSITION_ON_CLEANUP_FAILURE,
            FAILURE,
            CleaningUp,
            Inactive,
        ),
        edge(
            T::TRANSITION_ON_CLEANUP_ERROR,
            ERROR,
            CleaningUp,
            ErrorProcessing,
        ),
        edge(T::TRANSITION_ACTIVATE, "activate", Inactive, Activating),
        edge(
            T::TRANSITION_ON_ACTIVATE_SUCCESS,
            SUCCESS,
            Activating,
            Active,
        ),
        edge(
            T::TRANSITION_ON_ACTIVATE_FAILURE,
            FAILURE,
            Activating,
            Inactive,
        ),
        edge(
            T::TRANSITION_ON_ACTIVATE_ERROR,
            ERROR,
            Activating,
            ErrorProcessing,
        ),
        edge(T::TRANSITION_DEACTIVATE, "deactivate", Active, Deactivating),
        edge(
            T::TRANSITION_ON_DEACTIVATE_SUCCESS,
            SUCCESS,
            Deactivating,
            Inactive,
        ),
        edge(
            T::TRANSITION_ON_DEACTIVATE_FAILURE,
            FAILURE,
            Deactivating,
            Active,
        ),
        edge(
            T::TRANSITION_ON_DEACTIVATE_ERROR,
            ERROR,
            Deactivating,
            ErrorProcessing,
        ),
        edge(
            T::TRANSITION_UNCONFIGURED_SHUTDOWN,
            "shutdown",
            Unconfigured,
            ShuttingDown,
        ),
        edge(
            T::TRANSITION_INACTIVE_SHUTDOWN,
            "shutdown",
            Inactive,
            ShuttingDown,
        ),
        edge(
            T::TRANSITION_ACTIVE_SHUTDOWN,
            "shutdown",
            Active,
            ShuttingDown,
        ),
        edge(
            T::TRANSITION_ON_SHUTDOWN_SUCCESS,
            SUCCESS,
            ShuttingDown,
            Finalized,
        ),
        edge(
            T::TRANSITION_ON_SHUTDOWN_FAILURE,
            FAILURE,
            ShuttingDown,
            Finalized,
        ),
        edge(
            T::TRANSITION_ON_SHUTDOWN_ERROR,
            ERROR,
            ShuttingDown,
            ErrorProcessing,
        ),
        edge(
            T::TRANSITION_ON_ERROR_SUCCESS,
            SUCCESS,
            ErrorProcessing,
            Unconfigured,
        ),
        edge(
            T::TRANSITION_ON_ERROR_FAILURE,
            FAILURE,
            ErrorProcessing,
            Finalized,
        ),
        edge(
            T::TRANSITION_ON_ERROR_ERROR,
            ERROR,
            ErrorProcessing,
            Finalized,
        ),
    ]
};

/// The edges leaving `state`, in graph order.
pub fn transitions_from(state: StateId) -> impl Iterator<Item = &'static TransitionDef> {
    GRAPH.iter().filter(move |t| t.start == state)
}

/// The edge from `state` with this outcome id (e.g. the configure success).
fn edge_by_id(state: StateId, id: u8) -> &'static TransitionDef {
    transitions_from(state)
        .find(|t| t.id == id)
        .expect("the graph has every outcome edge of our transitions")
}

/// A model file a configured node loaded, with its content hash.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelFile {
    /// What it is, named after its parameter (`base_policy_model.safetensors`,
    /// `cola.gradient_buffer`).
    pub label: String,
    pub path: PathBuf,
    /// SHA-256 of the file content, lower-case hex.
    pub sha256: String,
}

/// What a successful configure produced.
pub struct Configured<C> {
    pub core: C,
    pub models: Vec<ModelFile>,
}

/// The node's configure step: load and check everything the core needs.
pub type ConfigureFn<C> = Box<dyn FnMut() -> anyhow::Result<Configured<C>>>;

/// Why a change_state request was refused (no transition ran).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ChangeError {
    #[error("transition {requested} is not available in state {state} (available: {available})")]
    NotAvailable {
        requested: String,
        state: &'static str,
        available: String,
    },
}

/// What a transition did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChangeOutcome {
    /// The requested (public) transition.
    pub transition: TransitionDef,
    /// The callback succeeded (the change_state answer).
    pub success: bool,
    /// Where the node is now.
    pub state: StateId,
    /// Why the callback failed (configure only).
    pub failure: Option<String>,
}

/// A managed node's lifecycle around its core `C`: the core exists while
/// the node is inactive or active.
pub struct Managed<C> {
    state: StateId,
    configure: ConfigureFn<C>,
    configured: Option<Configured<C>>,
    last_failure: Option<String>,
    events: Vec<TransitionEvent>,
    /// Inputs dropped because the node was not active: total, and since the
    /// last transition (the first of a streak is logged).
    ignored_total: u64,
    ignored_since_transition: u64,
}

impl<C> Managed<C> {
    /// Unconfigured, as a new rclcpp lifecycle node.
    pub fn new(configure: ConfigureFn<C>) -> Self {
        Self {
            state: StateId::Unconfigured,
            configure,
            configured: None,
            last_failure: None,
            events: Vec::with_capacity(4),
            ignored_total: 0,
            ignored_since_transition: 0,
        }
    }

    pub fn state(&self) -> StateId {
        self.state
    }

    /// The core, only while active (the node answers only then).
    pub fn active_mut(&mut self) -> Option<&mut C> {
        match (self.state, self.configured.as_mut()) {
            (StateId::Active, Some(c)) => Some(&mut c.core),
            _ => None,
        }
    }

    /// The core while configured (inactive or active).
    pub fn core(&self) -> Option<&C> {
        self.configured.as_ref().map(|c| &c.core)
    }

    pub fn core_mut(&mut self) -> Option<&mut C> {
        self.configured.as_mut().map(|c| &mut c.core)
    }

    /// The model files of the configured core (empty when unconfigured).
    pub fn models(&self) -> &[ModelFile] {
        self.configured.as_ref().map_or(&[], |c| &c.models)
    }

    /// Why the last configure failed, until a configure succeeds.
    pub fn last_failure(&self) -> Option<&str> {
        self.last_failure.as_deref()
    }

    /// Counts an input dropped because the node is not active; true for the
    /// first one since the last transition (log that one).
    pub fn ignore_input(&mut self) -> bool {
        self.ignored_total += 1;
        self.ignored_since_transition += 1;
        self.ignored_since_transition == 1
    }

    /// Inputs dropped while not active, since start.
    pub fn ignored_total(&self) -> u64 {
        self.ignored_total
    }

    /// Transition events since the last call, to publish on
    /// `<node>/transition_event` (two per transition: into the transition
    /// state, then out of it).
    pub fn drain_events(&mut self) -> std::vec::Drain<'_, TransitionEvent> {
        self.events.drain(..)
    }

    /// The public transitions available now (`get_available_transitions`).
    pub fn available_transitions(&self) -> Vec<TransitionDescription> {
        transitions_from(self.state)
            .map(TransitionDef::description)
            .collect()
    }

    /// Finds the requested transition among those available now: by label
    /// when one is given (as rclcpp does), else by id.
    pub fn resolve(&self, id: u8, label: &str) -> Result<TransitionDef, ChangeError> {
        let found = transitions_from(self.state)
            .find(|t| {
                if label.is_empty() {
                    t.id == id
                } else {
                    t.label == label
                }
            })
            .copied();
        found.ok_or_else(|| ChangeError::NotAvailable {
            requested: if label.is_empty() {
                format!("id {id}")
            } else {
                format!("`{label}`")
            },
            state: self.state.label(),
            available: transitions_from(self.state)
                .map(|t| format!("{} ({})", t.label, t.id))
                .collect::<Vec<_>>()
                .join(", "),
        })
    }

    /// Runs a transition requested by id or label; `now_ns` stamps its
    /// events (nanoseconds since the epoch).
    pub fn change(
        &mut self,
        id: u8,
        label: &str,
        now_ns: u64,
    ) -> Result<ChangeOutcome, ChangeError> {
        let t = self.resolve(id, label)?;
        self.ignored_since_transition = 0;
        self.record(&t, now_ns);
        let mut failure = None;
        let outcome = match t.id {
            Transition::TRANSITION_CONFIGURE => match (self.configure)() {
                Ok(configured) => {
                    self.configured = Some(configured);
                    self.last_failure = None;
                    Transition::TRANSITION_ON_CONFIGURE_SUCCESS
                }
                Err(e) => {
                    let why = format!("{e:#}");
                    self.last_failure = Some(why.clone());
                    failure = Some(why);
                    Transition::TRANSITION_ON_CONFIGURE_FAILURE
                }
            },
            Transition::TRANSITION_CLEANUP => {
                self.configured = None;
                Transition::TRANSITION_ON_CLEANUP_SUCCESS
            }
            Transition::TRANSITION_ACTIVATE => Transition::TRANSITION_ON_ACTIVATE_SUCCESS,
            Transition::TRANSITION_DEACTIVATE => Transition::TRANSITION_ON_DEACTIVATE_SUCCESS,
            _ => {
                // The three shutdowns.
                self.configured = None;
                Transition::TRANSITION_ON_SHUTDOWN_SUCCESS
            }
        };
        let done = *edge_by_id(t.goal, outcome);
        self.record(&done, now_ns);
        Ok(ChangeOutcome {
            transition: t,
            success: failure.is_none(),
            state: self.state,
            failure,
        })
    }

    /// `autostart`: configure, then activate. A failed configure is the
    /// error (the node then refuses to start).
    pub fn autostart(&mut self, now_ns: u64) -> anyhow::Result<()> {
        for id in [
            Transition::TRANSITION_CONFIGURE,
            Transition::TRANSITION_ACTIVATE,
        ] {
            if let Some(why) = self.change(id, "", now_ns)?.failure {
                anyhow::bail!(why);
            }
        }
        Ok(())
    }

    /// Takes the edge `t` and queues its event.
    fn record(&mut self, t: &TransitionDef, now_ns: u64) {
        debug_assert_eq!(t.start, self.state);
        self.state = t.goal;
        self.events.push(TransitionEvent {
            timestamp: now_ns,
            transition: t.msg(),
            start_state: t.start.msg(),
            goal_state: t.goal.msg(),
        });
    }
}

/// Every state (`get_available_states`).
pub fn available_states() -> Vec<State> {
    StateId::ALL.iter().map(|s| s.msg()).collect()
}

/// Every edge (`get_transition_graph`).
pub fn transition_graph() -> Vec<TransitionDescription> {
    GRAPH.iter().map(TransitionDef::description).collect()
}

/// Nanoseconds since the Unix epoch (transition event stamps).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;
    use std::rc::Rc;

    /// A managed "core" that is a number; configure fails while `fail` is set.
    fn managed(fail: Rc<Cell<bool>>) -> Managed<u32> {
        let calls = Cell::new(0u32);
        Managed::new(Box::new(move || {
            calls.set(calls.get() + 1);
            if fail.get() {
                anyhow::bail!("model file m.safetensors does not exist");
            }
            Ok(Configured {
                core: calls.get(),
                models: vec![ModelFile {
                    label: "m".into(),
                    path: "m.safetensors".into(),
                    sha256: "ab".into(),
                }],
            })
        }))
    }

    fn ids(m: &Managed<u32>) -> Vec<u8> {
        m.available_transitions()
            .iter()
            .map(|t| t.transition.id)
            .collect()
    }

    #[test]
    fn ids_and_labels_are_those_of_lifecycle_msgs() {
        assert_eq!(StateId::Unconfigured.id(), 1);
        assert_eq!(StateId::Inactive.id(), 2);
        assert_eq!(StateId::Active.id(), 3);
        assert_eq!(StateId::Finalized.id(), 4);
        assert_eq!(StateId::ErrorProcessing.id(), 15);
        let states = available_states();
        assert_eq!(states.len(), 11);
        assert_eq!(states[1].label, "unconfigured");
        assert_eq!(states[6].label, "cleaningup");
        let graph = transition_graph();
        assert_eq!(graph.len(), 25);
        let public: Vec<(u8, &str)> = GRAPH
            .iter()
            .filter(|t| t.id < 10)
            .map(|t| (t.id, t.label))
            .collect();
        assert_eq!(
            public,
            [
                (1, "configure"),
                (2, "cleanup"),
                (3, "activate"),
                (4, "deactivate"),
                (5, "shutdown"),
                (6, "shutdown"),
                (7, "shutdown")
            ]
        );
        // Every state but finalized has a way out; every outcome edge of a
        // transition state exists.
        for s in StateId::ALL {
            let n = transitions_from(s).count();
            match s {
                StateId::Unknown | StateId::Finalized => assert_eq!(n, 0, "{s:?}"),
                _ => assert!(n >= 2, "{s:?}"),
            }
        }
    }

    #[test]
    fn full_cycle_with_events() {
        let mut m = managed(Rc::new(Cell::new(false)));
        assert_eq!(m.state(), StateId::Unconfigured);
        assert_eq!(ids(&m), [1, 5]);
        assert!(m.active_mut().is_none() && m.core().is_none());

        let out = m.change(Transition::TRANSITION_CONFIGURE, "", 7).unwrap();
        assert!(out.success && out.failure.is_none());
        assert_eq!(out.state, StateId::Inactive);
        assert_eq!(m.core(), Some(&1));
        assert!(m.active_mut().is_none(), "inactive: no answers");
        assert_eq!(m.models().len(), 1);
        let ev: Vec<_> = m.drain_events().collect();
        assert_eq!(ev.len(), 2);
        assert_eq!((ev[0].start_state.id, ev[0].goal_state.id), (1, 10));
        assert_eq!(
            (ev[0].transition.id, ev[0].transition.label.as_str()),
            (1, "configure")
        );
        assert_eq!((ev[1].start_state.id, ev[1].goal_state.id), (10, 2));
        assert_eq!(ev[1].transition.id, 10);
        assert_eq!(ev[1].transition.label, "transition_success");
        assert_eq!(ev[1].timestamp, 7);
        assert_eq!(ids(&m), [2, 3, 6]);

        m.change(0, "activate", 8).unwrap();
        assert_eq!(m.state(), StateId::Active);
        assert_eq!(m.active_mut(), Some(&mut 1));
        assert_eq!(ids(&m), [4, 7]);

        m.change(Transition::TRANSITION_DEACTIVATE, "", 9).unwrap();
        assert_eq!(m.state(), StateId::Inactive);
        assert!(m.active_mut().is_none());
        assert_eq!(m.core(), Some(&1), "deactivate keeps the core");

        m.change(Transition::TRANSITION_CLEANUP, "", 10).unwrap();
        assert_eq!(m.state(), StateId::Unconfigured);
        assert!(m.core().is_none() && m.models().is_empty());

        // A second configure loads again.
        m.change(Transition::TRANSITION_CONFIGURE, "", 11).unwrap();
        assert_eq!(m.core(), Some(&2));
        m.change(0, "activate", 12).unwrap();
        let out = m.change(0, "shutdown", 13).unwrap();
        assert_eq!(out.transition.id, Transition::TRANSITION_ACTIVE_SHUTDOWN);
        assert_eq!(m.state(), StateId::Finalized);
        assert!(m.core().is_none());
        assert!(ids(&m).is_empty());
        let last: Vec<_> = m.drain_events().collect();
        assert_eq!(last.len(), 12);
        assert_eq!((last[11].start_state.id, last[11].goal_state.id), (12, 4));
    }

    #[test]
    fn invalid_transitions_are_refused_without_events() {
        let mut m = managed(Rc::new(Cell::new(false)));
        let err = m
            .change(Transition::TRANSITION_ACTIVATE, "", 1)
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "transition id 3 is not available in state unconfigured (available: configure (1), \
             shutdown (5))"
        );
        assert!(m.change(0, "deactivate", 1).is_err());
        // Internal transitions cannot be requested.
        assert!(m
            .change(Transition::TRANSITION_ON_CONFIGURE_SUCCESS, "", 1)
            .is_err());
        // The shutdown of another state is not this state's.
        assert!(m
            .change(Transition::TRANSITION_ACTIVE_SHUTDOWN, "", 1)
            .is_err());
        assert_eq!(m.state(), StateId::Unconfigured);
        assert_eq!(m.drain_events().count(), 0);
        m.change(Transition::TRANSITION_UNCONFIGURED_SHUTDOWN, "", 1)
            .unwrap();
        assert!(m.change(Transition::TRANSITION_CONFIGURE, "", 1).is_err());
    }

    #[test]
    fn failed_configure_stays_unconfigured_with_the_reason() {
        let fail = Rc::new(Cell::new(true));
        let mut m = managed(Rc::clone(&fail));
        let out = m.change(Transition::TRANSITION_CONFIGURE, "", 1).unwrap();
        assert!(!out.success);
        assert_eq!(out.state, StateId::Unconfigured);
        let why = "model file m.safetensors does not exist";
        assert_eq!(out.failure.as_deref(), Some(why));
        assert_eq!(m.last_failure(), Some(why));
        let ev: Vec<_> = m.drain_events().collect();
        assert_eq!((ev[1].transition.id, ev[1].goal_state.id), (11, 1));
        assert_eq!(ev[1].transition.label, "transition_failure");
        // Fixed: the next configure succeeds and forgets the failure.
        fail.set(false);
        assert!(m.change(0, "configure", 2).unwrap().success);
        assert_eq!(m.last_failure(), None);
        assert_eq!(m.state(), StateId::Inactive);
    }

    #[test]
    fn autostart_configures_and_activates_or_fails_with_the_reason() {
        let mut m = managed(Rc::new(Cell::new(false)));
        m.autostart(5).unwrap();
        assert_eq!(m.state(), StateId::Active);
        assert_eq!(m.drain_events().count(), 4);
        let mut m = managed(Rc::new(Cell::new(true)));
        let err = m.autostart(5).unwrap_err();
        assert_eq!(err.to_string(), "model file m.safetensors does not exist");
        assert_eq!(m.state(), StateId::Unconfigured);
    }

    #[test]
    fn ignored_inputs_are_counted_and_the_first_of_a_streak_flagged() {
        let mut m = managed(Rc::new(Cell::new(false)));
        assert!(m.ignore_input());
        assert!(!m.ignore_input());
        m.change(0, "configure", 1).unwrap();
        assert!(m.ignore_input(), "a new streak after a transition");
        assert_eq!(m.ignored_total(), 3);
    }
}
