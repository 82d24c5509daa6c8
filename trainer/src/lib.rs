//! `lkmrl-trainer`: the offline trainer of LK-MRL.
//!
//! It reuses the simulator crate and the vehicle-side agent crate and trains,
//! with tch (libtorch), every model the nodes load: the level-1 pedestrian,
//! the level-1 car base policy (A3C), the per-type COLA gradient buffer and
//! the level-2 car; and it runs the paper's experiments through the agent
//! crate (`eval`). The outputs are the agent crate's model files
//! (safetensors + JSON sidecar), loadable without libtorch.
//!
//! Building needs libtorch 2.13.0: run `launch_scripts/setup_libtorch.sh`
//! once (see `docs/libtorch.md`).

pub mod a3c;
pub mod bench;
pub mod buffer;
pub mod commands;
pub mod config;
pub mod eval;
pub mod experiments;
pub mod net;
pub mod parallel;
pub mod pipeline;
pub mod plot;
pub mod protocol;
pub mod protocol_report;
pub mod report;
pub mod scenes;
