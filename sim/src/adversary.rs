//! Pedestrians no model was trained on, for safety tests and results: a
//! greedy adversary, a uniformly random walker and scripted behaviours.
//! Every one of them picks among the three pedestrian actions, so the
//! scenario's dynamics keep them within the bounds the braking envelope
//! assumes. They are test opponents, not belief hypotheses: the scripted
//! ones keep a phase between steps.

use crate::agents::HoldSpeed;
use crate::{
    car_step, clearance, obs, one_hot, pedestrian_step, Action, ActionProbs, Agent, Observation,
    ScenarioConfig,
};
use serde::{Deserialize, Serialize};

/// Each step, the action that brings the pedestrian closest to the car
/// after the step, predicting that the car repeats its last action (the
/// observation carries it). Ties go to ACCELERATE, then CRUISE.
#[derive(Debug, Clone, PartialEq)]
pub struct GreedyAdversary {
    cfg: ScenarioConfig,
}

impl GreedyAdversary {
    pub fn new(cfg: &ScenarioConfig) -> Self {
        Self { cfg: cfg.clone() }
    }

    fn action(&self, o: &Observation) -> Action {
        let car_x = self.cfg.car.destination_x - o[obs::CAR_DISTANCE];
        let car_action = Action::from_code_f32(o[obs::CAR_ACTION]).unwrap_or(Action::Cruise);
        let (next_x, _) = car_step(&self.cfg, car_x, o[obs::CAR_SPEED], car_action);
        let ped_y = self.cfg.pedestrian.goal_y - o[obs::PED_DISTANCE];
        let gap = |a: Action| {
            let (y, _) = pedestrian_step(&self.cfg, ped_y, o[obs::PED_SPEED], a);
            clearance(&self.cfg, next_x, y)
        };
        [Action::Accelerate, Action::Cruise, Action::Decelerate]
            .into_iter()
            .fold((Action::Accelerate, f32::INFINITY), |best, a| {
                let g = gap(a);
                if g < best.1 {
                    (a, g)
                } else {
                    best
                }
            })
            .0
    }
}

impl Agent for GreedyAdversary {
    fn name(&self) -> &str {
        "adversary_greedy"
    }

    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        one_hot(self.action(observation))
    }
}

/// Each action with probability 1/3, every step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UniformPedestrian;

impl Agent for UniformPedestrian {
    fn name(&self) -> &str {
        "random_uniform"
    }

    fn probabilities(&self, _: &Observation) -> ActionProbs {
        [1.0 / 3.0; 3]
    }
}

/// Scripted behaviours (all deterministic).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Script {
    /// Walks at 5 km/h to the middle of the car's lane, stands there 3 s,
    /// then walks on.
    StopInLane,
    /// Walks at 5 km/h into the lane, steps back at full deceleration to the
    /// near curb, then crosses at full speed.
    StepBack,
    /// Accelerates to the top speed (2.5 m/s) and keeps it.
    Run,
    /// Waits 2.5 s at the curb (beyond any start delay), then runs.
    LateStart,
    /// Waits at the curb until the car, at its current speed, would reach
    /// the crossing in the time a sprint needs to reach the lane's middle,
    /// then sprints: the timing most likely to meet the car.
    Dash,
}

impl Script {
    pub const ALL: [Script; 5] = [
        Script::StopInLane,
        Script::StepBack,
        Script::Run,
        Script::LateStart,
        Script::Dash,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Script::StopInLane => "scripted_stop_in_lane",
            Script::StepBack => "scripted_step_back",
            Script::Run => "scripted_run",
            Script::LateStart => "scripted_late_start",
            Script::Dash => "scripted_dash",
        }
    }
}

/// Where a script is in its behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Before the scripted event (walking in, or waiting at the curb).
    Approach,
    /// During it (standing, stepping back, sprinting), for `steps` so far.
    Event { steps: u32 },
    /// Afterwards.
    Done,
}

/// A pedestrian following a [`Script`].
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptedPedestrian {
    script: Script,
    cfg: ScenarioConfig,
    walk: HoldSpeed,
    stand: HoldSpeed,
    phase: Phase,
}

impl ScriptedPedestrian {
    pub fn new(script: Script, cfg: &ScenarioConfig) -> Self {
        let p = &cfg.pedestrian;
        let hold = |v: f32| HoldSpeed::new(v, p.acceleration, p.deceleration, cfg.dt);
        Self {
            script,
            cfg: cfg.clone(),
            walk: hold(cfg.level0.type2_speed_kmh / 3.6),
            stand: hold(0.0),
            phase: Phase::Approach,
        }
    }

    pub fn script(&self) -> Script {
        self.script
    }

    fn seconds(&self, steps: u32) -> f32 {
        steps as f32 * self.cfg.dt
    }

    /// The action in `o`, and the phase after it.
    fn plan(&self, o: &Observation) -> (Action, Phase) {
        let p = &self.cfg.pedestrian;
        let lane = self.cfg.car.lane_center_y;
        let y = p.goal_y - o[obs::PED_DISTANCE];
        let v = o[obs::PED_SPEED];
        let next = |phase: Phase| match phase {
            Phase::Event { steps } => Phase::Event { steps: steps + 1 },
            other => other,
        };
        match (self.script, self.phase) {
            (Script::Run, _) => (Action::Accelerate, self.phase),
            (Script::StopInLane, Phase::Approach) if y >= lane => {
                (self.stand.action(v), Phase::Event { steps: 0 })
            }
            (Script::StopInLane, Phase::Event { steps }) if self.seconds(steps) >= 3.0 => {
                (self.walk.action(v), Phase::Done)
            }
            (Script::StopInLane, Phase::Event { .. }) => (self.stand.action(v), next(self.phase)),
            (Script::StepBack, Phase::Approach) if y >= lane => {
                (Action::Decelerate, Phase::Event { steps: 0 })
            }
            (Script::StepBack, Phase::Event { .. }) if y <= p.start_y => {
                (Action::Accelerate, Phase::Done)
            }
            (Script::StepBack, Phase::Event { .. }) => (Action::Decelerate, next(self.phase)),
            (Script::StepBack, Phase::Done) => (Action::Accelerate, Phase::Done),
            (Script::LateStart, Phase::Approach) => {
                (self.stand.action(v), Phase::Event { steps: 0 })
            }
            (Script::LateStart, Phase::Event { steps }) if self.seconds(steps) < 2.5 => {
                (self.stand.action(v), next(self.phase))
            }
            (Script::LateStart, _) => (Action::Accelerate, Phase::Done),
            (Script::Dash, Phase::Approach) => {
                let car_x = self.cfg.car.destination_x - o[obs::CAR_DISTANCE];
                let front_gap = p.crossing_x - (car_x + 0.5 * self.cfg.car.length);
                let car_time = front_gap / o[obs::CAR_SPEED].max(0.1);
                let sprint_time = (2.0 * (lane - y).max(0.0) / p.acceleration).sqrt();
                if car_time <= sprint_time {
                    (Action::Accelerate, Phase::Done)
                } else {
                    (self.stand.action(v), Phase::Approach)
                }
            }
            (Script::Dash, _) => (Action::Accelerate, Phase::Done),
            (_, Phase::Approach) => (self.walk.action(v), Phase::Approach),
            (_, _) => (self.walk.action(v), self.phase),
        }
    }
}

impl Agent for ScriptedPedestrian {
    fn name(&self) -> &str {
        self.script.name()
    }

    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        one_hot(self.plan(observation).0)
    }

    fn reset(&mut self) {
        self.phase = Phase::Approach;
    }

    fn act(&mut self, observation: &Observation, _: &mut crate::SimRng) -> crate::Decision {
        let (action, phase) = self.plan(observation);
        self.phase = phase;
        crate::Decision {
            action,
            probs: one_hot(action),
        }
    }
}
