//! Agents: one trait for everything that picks an action from an
//! observation, and the paper's scripted level-0 agents. Learned policies
//! (in `lkmrl-agent`) implement the same trait.

use crate::{
    obs, sample_action, Action, ActionProbs, Envelope, Observation, PhantomBounds, ReachSet,
    ScenarioConfig, SceneView, SimRng,
};
use serde::{Deserialize, Serialize};

/// An action together with the distribution it was drawn from, so a belief
/// filter or COLA can reuse the probabilities without a second evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    pub action: Action,
    pub probs: ActionProbs,
}

/// Observation in, action out.
pub trait Agent {
    /// Short stable name, e.g. `level0_type2`.
    fn name(&self) -> &str;

    /// The action distribution in this observation. Pure: it must not depend
    /// on earlier calls, so a belief filter can evaluate it as a likelihood.
    fn probabilities(&self, observation: &Observation) -> ActionProbs;

    /// Called at the start of every episode (adaptive agents restore their base).
    fn reset(&mut self) {}

    /// Picks this step's action. Adaptive agents may also update themselves here.
    fn act(&mut self, observation: &Observation, rng: &mut SimRng) -> Decision {
        let probs = self.probabilities(observation);
        Decision {
            action: sample_action(&probs, rng),
            probs,
        }
    }
}

impl<A: Agent + ?Sized> Agent for Box<A> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        (**self).probabilities(observation)
    }
    fn reset(&mut self) {
        (**self).reset()
    }
    fn act(&mut self, observation: &Observation, rng: &mut SimRng) -> Decision {
        (**self).act(observation, rng)
    }
}

/// A car that decides on the whole scene: the scripted cars (the rule car,
/// the paper's level-0 car). Learned cars decide through
/// `lkmrl_agent::CarController`, which takes these as base policies too.
pub trait SceneCar {
    /// Short stable name, e.g. `rule_car`.
    fn name(&self) -> &str;

    /// Called at the start of every episode.
    fn reset(&mut self) {}

    /// This step's action (with its distribution) in `view`.
    fn act(&mut self, view: &SceneView, rng: &mut SimRng) -> Decision;
}

/// The deterministic choice `action` as a [`Decision`], drawn like any
/// other so every car consumes its random stream alike.
pub(crate) fn scripted(action: Action, rng: &mut SimRng) -> Decision {
    let probs = one_hot(action);
    Decision {
        action: sample_action(&probs, rng),
        probs,
    }
}

/// The paper's three level-0 pedestrian types.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PedestrianType {
    /// Random each step (cruise 0.20, accelerate 0.43, move backward 0.37).
    Type1,
    /// Accelerates to 5 km/h and holds it.
    Type2,
    /// Accelerates to 3 km/h and holds it.
    Type3,
}

impl PedestrianType {
    pub const ALL: [PedestrianType; 3] = [
        PedestrianType::Type1,
        PedestrianType::Type2,
        PedestrianType::Type3,
    ];

    /// Stable name used in configs, messages and reports.
    pub fn name(self) -> &'static str {
        match self {
            PedestrianType::Type1 => "level0_type1",
            PedestrianType::Type2 => "level0_type2",
            PedestrianType::Type3 => "level0_type3",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// "Accelerate to a target speed and hold it" with discrete actions: speed
/// up while more than half a speed increment below the target, slow down
/// while more than half a decrement above, otherwise cruise. The held speed
/// is within half an increment of the target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct HoldSpeed {
    target: f32,
    up_margin: f32,
    down_margin: f32,
}

impl HoldSpeed {
    pub(crate) fn new(target: f32, acceleration: f32, deceleration: f32, dt: f32) -> Self {
        Self {
            target,
            up_margin: 0.5 * acceleration * dt,
            down_margin: 0.5 * deceleration * dt,
        }
    }

    #[inline]
    pub(crate) fn action(&self, speed: f32) -> Action {
        if speed < self.target - self.up_margin {
            Action::Accelerate
        } else if speed > self.target + self.down_margin {
            Action::Decelerate
        } else {
            Action::Cruise
        }
    }
}

/// The distribution that always picks `action`.
pub fn one_hot(action: Action) -> ActionProbs {
    let mut p = [0.0; 3];
    p[action.index()] = 1.0;
    p
}

/// A level-0 pedestrian: ignores the car.
#[derive(Debug, Clone, PartialEq)]
pub struct Level0Pedestrian {
    kind: PedestrianType,
    random_probs: ActionProbs,
    hold: HoldSpeed,
}

impl Level0Pedestrian {
    pub fn new(kind: PedestrianType, cfg: &ScenarioConfig) -> Self {
        let p = &cfg.pedestrian;
        let kmh = match kind {
            PedestrianType::Type3 => cfg.level0.type3_speed_kmh,
            _ => cfg.level0.type2_speed_kmh,
        };
        let t1 = &cfg.level0.type1;
        let mut random_probs = [0.0; 3];
        random_probs[Action::Decelerate.index()] = t1.decelerate;
        random_probs[Action::Cruise.index()] = t1.cruise;
        random_probs[Action::Accelerate.index()] = t1.accelerate;
        Self {
            kind,
            random_probs,
            hold: HoldSpeed::new(kmh / 3.6, p.acceleration, p.deceleration, cfg.dt),
        }
    }

    pub fn kind(&self) -> PedestrianType {
        self.kind
    }
}

impl Agent for Level0Pedestrian {
    fn name(&self) -> &str {
        self.kind.name()
    }

    #[inline]
    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        match self.kind {
            PedestrianType::Type1 => self.random_probs,
            _ => one_hot(self.hold.action(observation[obs::PED_SPEED])),
        }
    }
}

/// A pedestrian that walks at a set speed along its line: accelerates to
/// it and holds it (started at it, it keeps it). Used for the protocol
/// tests' pedestrians and for hidden pedestrians stepping out.
#[derive(Debug, Clone, PartialEq)]
pub struct Walker {
    hold: HoldSpeed,
    name: String,
}

impl Walker {
    /// Walks at `speed` m/s.
    pub fn new(speed: f32, cfg: &ScenarioConfig) -> Self {
        let p = &cfg.pedestrian;
        Self {
            hold: HoldSpeed::new(speed, p.acceleration, p.deceleration, cfg.dt),
            name: crate::PedestrianModel::walk(speed * 3.6)
                .name()
                .into_owned(),
        }
    }
}

impl Agent for Walker {
    fn name(&self) -> &str {
        &self.name
    }

    #[inline]
    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        one_hot(self.hold.action(observation[obs::PED_SPEED]))
    }
}

/// The level-0 car: accelerates to the configured speed (10 m/s) and
/// cruises, ignoring the pedestrian.
#[derive(Debug, Clone, PartialEq)]
pub struct Level0Car {
    hold: HoldSpeed,
}

impl Level0Car {
    pub fn new(cfg: &ScenarioConfig) -> Self {
        let c = &cfg.car;
        Self {
            hold: HoldSpeed::new(cfg.level0.car_speed, c.acceleration, c.braking, cfg.dt),
        }
    }
}

impl Agent for Level0Car {
    fn name(&self) -> &str {
        "level0_car"
    }

    #[inline]
    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        one_hot(self.hold.action(observation[obs::CAR_SPEED]))
    }
}

impl SceneCar for Level0Car {
    fn name(&self) -> &str {
        "level0_car"
    }

    fn act(&mut self, view: &SceneView, rng: &mut SimRng) -> Decision {
        scripted(self.hold.action(view.car.speed), rng)
    }
}

/// Settings of [`RuleCar`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuleCarConfig {
    /// Speed the car drives at when the envelope lets it, m/s.
    pub target_speed: f32,
    /// Margin of its braking envelope, m (see [`Envelope::new`]).
    pub margin: f32,
}

impl Default for RuleCarConfig {
    /// The values picked on validation seeds (`docs/results/rule_car.md`).
    fn default() -> Self {
        Self {
            target_speed: 13.9,
            margin: 0.05,
        }
    }
}

/// The rule car: drive at a target speed, and whenever the braking envelope
/// refuses that (some pedestrian motion within the bounds could reach the
/// lane while the car is in the crossing zone), take the envelope's
/// fallback — BRAKE, or ACCELERATE once committed to clearing the crossing.
/// Uses the 12 observation values only; deterministic.
///
/// Over a scene it keeps every seen pedestrian and every phantom behind
/// the occluders clear at once, as the shield does (without the shield's
/// memory of pedestrians no longer seen).
#[derive(Debug, Clone, PartialEq)]
pub struct RuleCar {
    hold: HoldSpeed,
    envelope: Envelope,
    phantoms: PhantomBounds,
}

impl RuleCar {
    pub fn new(cfg: &ScenarioConfig, rule: &RuleCarConfig) -> Self {
        let c = &cfg.car;
        Self {
            hold: HoldSpeed::new(rule.target_speed, c.acceleration, c.braking, cfg.dt),
            envelope: Envelope::new(cfg, rule.margin),
            phantoms: PhantomBounds::default(),
        }
    }

    /// With phantoms placed by `bounds` (the shield's, by default its defaults).
    pub fn with_phantoms(mut self, bounds: PhantomBounds) -> Self {
        self.phantoms = bounds;
        self
    }

    /// The rule's action over a scene.
    pub fn scene_action(&self, view: &SceneView) -> Action {
        let car = self.envelope.car_point(view);
        let wanted = self.hold.action(car.speed);
        let mut reach = ReachSet::new();
        if !reach.add_observed(&self.envelope, view) {
            return Action::Decelerate;
        }
        reach.add_phantoms(&self.envelope, view, &self.phantoms);
        let peds = reach.as_slice();
        if self.envelope.admits_all(&car, peds, wanted, &[]).is_some() {
            return wanted;
        }
        self.envelope
            .fallback_all(&car, peds, &[], Some(wanted))
            .map_or(Action::Decelerate, |(action, _)| action)
    }
}

impl SceneCar for RuleCar {
    fn name(&self) -> &str {
        "rule_car"
    }

    fn act(&mut self, view: &SceneView, rng: &mut SimRng) -> Decision {
        scripted(self.scene_action(view), rng)
    }
}
