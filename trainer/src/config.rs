//! `config/train.yaml`: the whole level-k hierarchy in one file.

use crate::a3c::A3cConfig;
use anyhow::{Context, Result};
use lkmrl_sim::ScenarioConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Every setting of `lkmrl-train all` (and the defaults of the single
/// stages). Missing fields take the defaults; unknown fields are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Base seed; every stage derives its own from it.
    pub seed: u64,
    /// Scenario YAML (relative to this file); `None` = SPEC §2 defaults.
    pub scenario: Option<PathBuf>,
    /// Level-1 pedestrian vs the level-0 car.
    pub pedestrian: A3cConfig,
    /// Level-1 car (the vanilla A3C baseline) vs the mixture of level-0 types.
    pub car: A3cConfig,
    /// Level-2 car: the level-1 car fine-tuned against level-1 pedestrians.
    pub level2: A3cConfig,
    pub buffer: BufferConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        let level2 = A3cConfig {
            lr_schedule: vec![1e-4],
            max_episodes: 1000,
            log_every: 100,
            checkpoint_every: 0,
            plateau: crate::a3c::PlateauConfig {
                stop_at_final_plateau: false,
                ..Default::default()
            },
            ..Default::default()
        };
        Self {
            seed: 1,
            scenario: None,
            pedestrian: A3cConfig::default(),
            car: A3cConfig::default(),
            level2,
            buffer: BufferConfig::default(),
        }
    }
}

/// The COLA gradient buffer (SPEC §3): the base car policy is run, without
/// optimiser steps, against each hypothesis; every `window` steps the
/// gradient of the actor loss of that window is taken (`trainer/src/buffer.rs`
/// has the stored forms).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BufferConfig {
    /// Episodes per hypothesis (the paper stores 1000).
    pub episodes: usize,
    /// L: steps per window (one gradient each).
    pub window: usize,
    /// Windows kept per episode (the horizon / L covers every episode).
    pub max_windows: usize,
    /// Store gradients as f16 (half the size) rather than f32.
    pub f16: bool,
    /// Entropy bonus weight β in the stored loss, in unscaled reward units
    /// (0 = the pure policy gradient of the objective J, which has no
    /// entropy term).
    pub entropy_coef: f32,
    /// Clip each stored gradient to this global L2 norm (0 = no clipping:
    /// the stored gradient is the window's policy-gradient estimate).
    pub clip_norm: f32,
}

impl Default for BufferConfig {
    fn default() -> Self {
        Self {
            episodes: 1000,
            window: 10,
            max_windows: 60,
            f16: false,
            entropy_coef: 0.0,
            clip_norm: 0.0,
        }
    }
}

impl TrainConfig {
    pub fn from_file(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut cfg: TrainConfig =
            serde_yaml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if let Some(s) = &cfg.scenario {
            if s.is_relative() {
                cfg.scenario = Some(path.parent().unwrap_or(Path::new(".")).join(s));
            }
        }
        Ok(cfg)
    }

    pub fn scenario(&self) -> Result<ScenarioConfig> {
        match &self.scenario {
            Some(p) => Ok(ScenarioConfig::from_file(p)?),
            None => Ok(ScenarioConfig::default()),
        }
    }
}
