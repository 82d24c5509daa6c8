//! Checkpoint and resume by replay (chosen approach: store and re-simulate
//! the episodes in progress).
//!
//! A checkpoint is the whole [`TrainState`], taken right after the update
//! during which the episode count crossed a multiple of `checkpoint_every`
//! (after all of that update's episodes are counted): parameters, both Adam
//! states, the learning-rate index and plateau state, the curve and its
//! partial block, the step counter (so the entropy schedule
//! `entropy_at(env_steps)` continues where it was), the episode counters
//! (so the opponent curriculum too), and, per worker, its environments
//! after its last update as [`SlotRecord`]s: the episode index, the drawn
//! opponent and the actions the policy proposed so far. The environment,
//! the shield, the opponents and a slot's random stream are deterministic
//! functions of the episode seed and those proposals, so a resume
//! re-simulates each episode in progress ([`replay`]) and gets back the very
//! same environment, shield, random stream and running return, whatever
//! parameters chose the actions. Every float of the checkpoint round-trips
//! through JSON exactly (`serde_json`'s `float_roundtrip`; the test below
//! round-trips a whole state).
//!
//! Hence, with `workers = 1`, a run killed at any point (even with SIGKILL)
//! and resumed from its last checkpoint ends with the same model, curve and
//! optimiser state, bit for bit, as the run that was never interrupted (only
//! wall-clock fields differ); `trainer/tests/resume.rs` checks it with the
//! real binary. With more workers a resume loses no episode either (each
//! worker's record and episode counter are published with its own updates),
//! but the result is only statistically the same, as for any two runs. The
//! replay relies on the opponents being stateless between episodes apart
//! from [`Agent::reset`](lkmrl_sim::Agent::reset) (all the trainer's
//! opponents are).

use super::rollout::{Opponents, Slot};
use super::{A3cRun, TrainState};
use anyhow::{Context, Result};
use lkmrl_sim::{sample_action, Action};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// An episode in progress at a checkpoint: enough to re-simulate it exactly
/// (see the module docs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SlotRecord {
    /// The worker's episode index k (seed
    /// [`episode_seed`](super::episode_seed)`(stage seed, worker, k)`).
    pub episode: u64,
    /// The opponent drawn for it (index into the stage's opponents).
    pub opponent: usize,
    /// The actions the policy proposed so far, one digit
    /// ([`Action::index`]) per step.
    pub actions: String,
    /// The learner's return so far: the replay must end on it exactly.
    pub ret: f32,
}

/// Stores a worker's environments into its records (same order).
pub(super) fn record(slots: &[Slot], records: &mut Vec<SlotRecord>) {
    records.resize_with(slots.len(), SlotRecord::default);
    for (r, slot) in records.iter_mut().zip(slots) {
        r.episode = slot.episode;
        r.opponent = slot.opponent;
        r.actions.clone_from(&slot.actions);
        r.ret = slot.ret;
    }
}

/// The episode of `rec` re-simulated to where it was: the same environment,
/// shield, opponent and random stream, bit for bit.
pub(super) fn replay(
    run: &A3cRun<'_>,
    worker: usize,
    rec: &SlotRecord,
    opp: &mut Opponents,
) -> Result<Slot> {
    anyhow::ensure!(
        rec.opponent < opp.agents.len(),
        "checkpointed episode {} has opponent {} of {}",
        rec.episode,
        rec.opponent,
        opp.agents.len()
    );
    let mut slot = Slot::new(run, worker, rec.episode, Some(rec.opponent), opp);
    for c in rec.actions.bytes() {
        let proposed = match c {
            b'0'..=b'2' => Action::ALL[usize::from(c - b'0')],
            _ => anyhow::bail!("checkpointed episode {}: bad action {c}", rec.episode),
        };
        // The one uniform draw `sample_action` made when the policy chose
        // `proposed` (whatever its probabilities were).
        sample_action(&[1.0; 3], &mut slot.rng);
        let step = slot.step(run, proposed, opp);
        anyhow::ensure!(
            step.end.is_none(),
            "checkpointed episode {} ended during its replay (different scenario or settings?)",
            rec.episode
        );
    }
    anyhow::ensure!(
        slot.ret.to_bits() == rec.ret.to_bits(),
        "checkpointed episode {} replays to return {} instead of {} (different scenario or settings?)",
        rec.episode,
        slot.ret,
        rec.ret
    );
    Ok(slot)
}

/// Serde for an `f32` that may be −∞: JSON has no infinities, so it is
/// stored as `null`.
pub(super) mod neg_inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(x: &f32, s: S) -> Result<S::Ok, S::Error> {
        if x.is_finite() {
            s.serialize_some(x)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::NEG_INFINITY))
    }
}

/// Where a resumable checkpoint is kept.
#[derive(Debug, Clone)]
pub struct Checkpointing {
    pub path: PathBuf,
}

impl Checkpointing {
    pub fn load(&self) -> Result<Option<TrainState>> {
        if !self.path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&self.path)
            .with_context(|| format!("reading checkpoint {}", self.path.display()))?;
        let state: TrainState = serde_json::from_str(&text)
            .with_context(|| format!("parsing checkpoint {}", self.path.display()))?;
        Ok(Some(state))
    }

    /// Writes `state` atomically (a temporary file, then a rename).
    pub fn save(&self, state: &TrainState) -> Result<()> {
        let tmp = self.path.with_extension("tmp");
        std::fs::write(&tmp, serde_json::to_vec(state)?)
            .with_context(|| format!("writing checkpoint {}", tmp.display()))?;
        std::fs::rename(&tmp, &self.path)
            .with_context(|| format!("renaming checkpoint to {}", self.path.display()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::{CurveRow, EpisodeEnd, FinishedEpisode, FlatAdam};
    use super::*;
    use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
    use lkmrl_sim::SimRng;
    use rand::{Rng, SeedableRng};

    /// Random finite floats of every bit pattern (both signs, subnormals,
    /// the largest exponents).
    struct Bits(SimRng);

    impl Bits {
        fn f32(&mut self) -> f32 {
            loop {
                let x = f32::from_bits(self.0.random::<u32>());
                if x.is_finite() {
                    return x;
                }
            }
        }

        fn f64(&mut self) -> f64 {
            loop {
                let x = f64::from_bits(self.0.random::<u64>());
                if x.is_finite() {
                    return x;
                }
            }
        }

        fn f32s(&mut self, n: usize) -> Vec<f32> {
            (0..n).map(|_| self.f32()).collect()
        }

        fn adam(&mut self, n: usize) -> FlatAdam {
            FlatAdam::from_parts(self.f32s(n), self.f32s(n), self.0.random())
        }

        fn finished(&mut self, end: EpisodeEnd) -> FinishedEpisode {
            FinishedEpisode {
                ret: self.f32(),
                end,
                steps: self.0.random(),
                overrides: self.0.random(),
            }
        }

        fn row(&mut self) -> CurveRow {
            CurveRow {
                episodes: self.0.random(),
                env_steps: self.0.random(),
                updates: self.0.random(),
                wall_s: self.f64(),
                lr: self.f64(),
                mean_return: self.f32(),
                std_return: self.f32(),
                collision_rate: self.f32(),
                arrival_rate: self.f32(),
                crossing_rate: self.f32(),
                mean_episode_steps: self.f32(),
                override_rate: self.f32(),
            }
        }
    }

    fn f32_bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    fn adam_bits(a: &FlatAdam) -> (Vec<u32>, Vec<u32>, u64) {
        let (m, v, t) = a.parts();
        (f32_bits(m), f32_bits(v), t)
    }

    fn row_bits(r: &CurveRow) -> Vec<u64> {
        let CurveRow {
            episodes,
            env_steps,
            updates,
            wall_s,
            lr,
            mean_return,
            std_return,
            collision_rate,
            arrival_rate,
            crossing_rate,
            mean_episode_steps,
            override_rate,
        } = r;
        let mut v = vec![
            *episodes,
            *env_steps,
            *updates,
            wall_s.to_bits(),
            lr.to_bits(),
        ];
        v.extend(
            [
                mean_return,
                std_return,
                collision_rate,
                arrival_rate,
                crossing_rate,
                mean_episode_steps,
                override_rate,
            ]
            .map(|x| u64::from(x.to_bits())),
        );
        v
    }

    fn finished_bits(e: &FinishedEpisode) -> (u32, EpisodeEnd, u32, u32) {
        (e.ret.to_bits(), e.end, e.steps, e.overrides)
    }

    /// Every field of the two states, bit for bit. The destructuring lists
    /// every field without `..`, so a field added to `TrainState` does not
    /// compile here until it is compared too.
    fn assert_same_bits(a: &TrainState, b: &TrainState) {
        let TrainState {
            actor,
            critic,
            actor_adam,
            critic_adam,
            lr_index,
            episodes,
            env_steps,
            updates,
            worker_episodes,
            curve,
            wall_s_before,
            slots,
            plateau_best,
            plateau_stall,
            plateau_block,
            log_block,
            converged,
        } = a;
        assert_eq!(f32_bits(actor), f32_bits(&b.actor), "actor");
        assert_eq!(f32_bits(critic), f32_bits(&b.critic), "critic");
        assert_eq!(
            adam_bits(actor_adam),
            adam_bits(&b.actor_adam),
            "actor Adam"
        );
        assert_eq!(
            adam_bits(critic_adam),
            adam_bits(&b.critic_adam),
            "critic Adam"
        );
        assert_eq!(*lr_index, b.lr_index);
        assert_eq!(
            (*episodes, *env_steps, *updates),
            (b.episodes, b.env_steps, b.updates)
        );
        assert_eq!(worker_episodes, &b.worker_episodes);
        assert_eq!(
            curve.iter().map(row_bits).collect::<Vec<_>>(),
            b.curve.iter().map(row_bits).collect::<Vec<_>>(),
            "curve"
        );
        assert_eq!(wall_s_before.to_bits(), b.wall_s_before.to_bits());
        let record_bits = |s: &Vec<Vec<SlotRecord>>| {
            s.iter()
                .map(|w| {
                    w.iter()
                        .map(|r| (r.episode, r.opponent, r.actions.clone(), r.ret.to_bits()))
                        .collect::<Vec<_>>()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(record_bits(slots), record_bits(&b.slots), "slot records");
        assert_eq!(
            plateau_best.to_bits(),
            b.plateau_best.to_bits(),
            "plateau best"
        );
        assert_eq!(*plateau_stall, b.plateau_stall);
        assert_eq!(f32_bits(plateau_block), f32_bits(&b.plateau_block));
        assert_eq!(
            log_block.iter().map(finished_bits).collect::<Vec<_>>(),
            b.log_block.iter().map(finished_bits).collect::<Vec<_>>(),
            "curve block"
        );
        assert_eq!(*converged, b.converged);
    }

    fn round_trip(s: &TrainState) -> TrainState {
        let dir = std::env::temp_dir().join(format!("lkmrl-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let c = Checkpointing {
            path: dir.join(format!("state-{}.ckpt.json", s.episodes)),
        };
        c.save(s).unwrap();
        let back = c.load().unwrap().expect("the checkpoint just written");
        std::fs::remove_file(&c.path).unwrap();
        back
    }

    /// A checkpoint gives back the whole train state bit for bit (a resumed
    /// run must continue exactly): every field set, with random bit
    /// patterns for every float.
    #[test]
    fn a_checkpoint_round_trips_the_whole_train_state_exactly() {
        let mut r = Bits(SimRng::seed_from_u64(11));
        let mut s = TrainState::new(r.f32s(ACTOR_PARAMS), r.f32s(CRITIC_PARAMS), 2);
        s.actor_adam = r.adam(ACTOR_PARAMS);
        s.critic_adam = r.adam(CRITIC_PARAMS);
        s.lr_index = 2;
        (s.episodes, s.env_steps, s.updates) = (r.0.random(), r.0.random(), r.0.random());
        s.worker_episodes = vec![r.0.random(), r.0.random()];
        s.curve = (0..2000).map(|_| r.row()).collect();
        s.wall_s_before = r.f64();
        s.slots = vec![
            vec![
                SlotRecord {
                    episode: 3,
                    opponent: 2,
                    actions: "0122".into(),
                    ret: r.f32(),
                },
                SlotRecord::default(),
            ],
            vec![SlotRecord {
                episode: 9,
                opponent: 0,
                actions: "2".repeat(600),
                ret: r.f32(),
            }],
        ];
        s.plateau_best = r.f32();
        s.plateau_stall = 5;
        s.plateau_block = r.f32s(100_000);
        s.log_block = [
            EpisodeEnd::Collision,
            EpisodeEnd::Arrived,
            EpisodeEnd::Crossed,
            EpisodeEnd::Timeout,
        ]
        .into_iter()
        .cycle()
        .take(1000)
        .map(|e| r.finished(e))
        .collect();
        s.converged = true;
        assert_same_bits(&round_trip(&s), &s);
        // The plateau rule's initial −∞ (JSON has none: stored as null).
        let fresh = TrainState::new(vec![0.0; ACTOR_PARAMS], vec![-0.0; CRITIC_PARAMS], 1);
        let back = round_trip(&fresh);
        assert_eq!(back.plateau_best, f32::NEG_INFINITY);
        assert_same_bits(&back, &fresh);
    }
}
