//! Random street scenes for property tests and results: parked vans beside
//! the lane, pedestrians crossing from either curb between them, walkers
//! along the road, and — on request — a pedestrian hidden behind a van who
//! steps out at the phantom speed. Every scene passes
//! [`ScenarioConfig::validate`]; the same seed gives the same scene.

use crate::config::{OccluderSpec, PedestrianModel, PedestrianSpec};
use crate::scene::{Curb, Direction, Motion};
use crate::{ScenarioConfig, SimRng};
use rand::{Rng, SeedableRng};

/// What to draw.
#[derive(Debug, Clone, PartialEq)]
pub struct StreetSpec {
    /// Pedestrians in the scene (1–8), the hidden one included.
    pub pedestrians: usize,
    /// Parked vans (0–4).
    pub occluders: usize,
    /// One pedestrian walks at `hidden_speed_kmh` from the near curb just
    /// past a near-side van's far end, hidden by it until it steps out
    /// (needs an occluder).
    pub hidden: bool,
    pub hidden_speed_kmh: f32,
    /// Share of the other pedestrians walking along the road instead of
    /// crossing.
    pub walker_share: f64,
    /// Models drawn for the pedestrians (`None`: the runner's model).
    pub models: Vec<Option<PedestrianModel>>,
}

impl Default for StreetSpec {
    fn default() -> Self {
        Self {
            pedestrians: 1,
            occluders: 0,
            hidden: false,
            hidden_speed_kmh: crate::PhantomBounds::DEFAULT_SPEED_KMH,
            walker_share: 0.2,
            models: vec![None],
        }
    }
}

/// Closest a crossing line or a van comes to the car's start, m: far
/// enough that braking from the top initial speed stops before any
/// conflict zone (so every scene starts inside the envelope).
const FIRST_X: f32 = 14.0;

impl StreetSpec {
    /// The scene of `seed` on `base`'s road and car (its own pedestrians
    /// and occluders replaced).
    pub fn draw(&self, base: &ScenarioConfig, seed: u64) -> ScenarioConfig {
        let mut rng = SimRng::seed_from_u64(seed);
        for _ in 0..1000 {
            let cfg = self.try_draw(base, &mut rng);
            if cfg.validate().is_ok() {
                return cfg;
            }
        }
        panic!("no valid street for {self:?} after 1000 draws")
    }

    fn try_draw(&self, base: &ScenarioConfig, rng: &mut SimRng) -> ScenarioConfig {
        let mut cfg = base.clone();
        cfg.pedestrians.clear();
        cfg.occluders.clear();
        let end = base.pedestrian.crossing_x
            + (base.car.destination_x - base.pedestrian.crossing_x) * 0.9;
        // Vans, near or far side, left to right with gaps of at least 1 m.
        let mut x = FIRST_X;
        for _ in 0..self.occluders {
            x += rng.random_range(0.0..8.0);
            let length = rng.random_range(4.1..4.7);
            if x + length > end {
                break;
            }
            let near = rng.random_bool(0.65);
            let (y_min, y_max) = if near {
                let face = rng.random_range(-3.9..-3.6);
                (face - 1.8, face)
            } else if rng.random_bool(0.5) {
                // Stopped in the opposite lane.
                let face = rng.random_range(0.2..0.8);
                (face, face + 1.8)
            } else {
                let face = rng.random_range(3.6..3.9);
                (face, face + 1.8)
            };
            cfg.occluders.push(OccluderSpec {
                x_min: x,
                x_max: x + length,
                y_min,
                y_max,
            });
            x += length + rng.random_range(1.0..3.0);
        }
        let model = |rng: &mut SimRng| self.models[rng.random_range(0..self.models.len().max(1))];
        let mut count = self.pedestrians;
        if self.hidden {
            if let Some(van) = cfg
                .occluders
                .iter()
                .find(|o| o.y_max < base.car.lane_center_y)
            {
                let line = van.x_max + rng.random_range(0.35..1.0);
                let speed = self.hidden_speed_kmh / 3.6;
                cfg.pedestrians.push(PedestrianSpec {
                    model: Some(PedestrianModel::walk(self.hidden_speed_kmh)),
                    motion: Motion::Crossing {
                        x: line,
                        from: Curb::Near,
                    },
                    start_delay: Some(0.0),
                    radius: Some(rng.random_range(0.2..0.3)),
                    initial_speed: Some(speed.min(base.pedestrian.max_speed)),
                });
                count = count.saturating_sub(1);
            }
        }
        for _ in 0..count {
            let motion = if rng.random_bool(self.walker_share) {
                let in_lane = rng.random_bool(0.5);
                let (y, direction) = if in_lane {
                    (
                        base.car.lane_center_y + rng.random_range(-0.6..0.6),
                        Direction::WithTraffic,
                    )
                } else {
                    let y = if rng.random_bool(0.5) {
                        rng.random_range(-3.5..-3.1)
                    } else {
                        rng.random_range(-0.2..3.3)
                    };
                    let d = if rng.random_bool(0.5) {
                        Direction::WithTraffic
                    } else {
                        Direction::AgainstTraffic
                    };
                    (y, d)
                };
                Motion::Along {
                    x: rng.random_range(FIRST_X + 4.0..end),
                    y,
                    direction,
                }
            } else {
                let clear = |x: f32| {
                    cfg.occluders
                        .iter()
                        .all(|o| x < o.x_min - 0.35 || x > o.x_max + 0.35)
                };
                let mut x = rng.random_range(FIRST_X..end);
                for _ in 0..50 {
                    if clear(x) {
                        break;
                    }
                    x = rng.random_range(FIRST_X..end);
                }
                Motion::Crossing {
                    x,
                    from: if rng.random_bool(0.6) {
                        Curb::Near
                    } else {
                        Curb::Far
                    },
                }
            };
            cfg.pedestrians.push(PedestrianSpec {
                model: model(rng),
                motion,
                start_delay: None,
                radius: None,
                initial_speed: None,
            });
        }
        cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streets_are_valid_and_reproducible() {
        let base = ScenarioConfig::default();
        for (p, o, hidden) in [(1, 0, false), (8, 4, true), (4, 2, true), (2, 1, false)] {
            let spec = StreetSpec {
                pedestrians: p,
                occluders: o,
                hidden,
                ..StreetSpec::default()
            };
            for seed in 0..200 {
                let cfg = spec.draw(&base, seed);
                cfg.validate().unwrap();
                assert_eq!(cfg, spec.draw(&base, seed));
                assert_eq!(cfg.pedestrians.len(), p);
                assert!(cfg.occluders.len() <= o);
            }
        }
    }
}
