//! `lkmrl-bag render`: one episode of a bag drawn top-down, frame by frame,
//! as an animated GIF (plotters' GIF backend).
//!
//! A frame is one step: the road (curbs, lanes, destination), the parked
//! occluders, the ego car coloured by the command that answered the step
//! (with the point where it would stop braking from now), every pedestrian
//! of the scene with its track id and velocity, filled in the colour of its
//! most likely type (hollow when hidden from the car), and what the safety
//! shield keeps clear of: each seen or remembered pedestrian's reachable box
//! and conflict zone, and the phantoms behind the occluders. Below the road:
//! the command (action, policy proposal, probabilities, override reason)
//! and each track's belief.
//!
//! The shield's part is not in the bag: it is recomputed here with the
//! policy node's own shield (`lkmrl_agent::Shield`, the sim crate's
//! envelope) over the recorded scenes, fed the recorded commands, so it is
//! what the node's shield saw as far as the scenario (`--scenario`) and the
//! shield settings are the recording's. A bag of the single-pedestrian
//! topics (`/lkmrl/observation`, e.g. from `lkmrl-bag synth`) is drawn from
//! its observations: the SPEC pedestrian, no occluders. A bag holding
//! several simulator runs (episode ids starting at 0 again) is split into
//! runs; `--run` picks one.

use crate::topics::topic_name;
use anyhow::{bail, Context as _, Result};
use lkmrl_agent::{Shield, ShieldConfig};
use lkmrl_bags::BagReader;
use lkmrl_msgs::{
    ControlCommand, EpisodeStatus, Observation, PedestrianBelief, PedestrianBeliefArray,
    Scene as SceneMsg,
};
use lkmrl_nodes::ros::LkTopic;
use lkmrl_nodes::scene_msg::read_scene;
use lkmrl_sim::{
    Action, Envelope, Motion, ReachSet, RoadBox, ScenarioConfig, SceneSnapshot, SceneTracker,
    SceneView, SnapshotPedestrian,
};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What to draw and how.
#[derive(Debug, Clone)]
pub struct RenderOptions {
    /// Episode id to draw (`None`: the lowest of the run).
    pub episode: Option<u32>,
    /// Which simulator run of the bag, from 0 (see [`render`]).
    pub run: u32,
    /// The recording's scenario: road constants (checked against each
    /// scene), car and pedestrian dynamics (the shield's reach).
    pub scenario: ScenarioConfig,
    /// The recording policy node's shield settings.
    pub shield: ShieldConfig,
    /// Frame size in pixels.
    pub size: (u32, u32),
    /// Display time of a frame, ms (50 = real time at dt = 0.05 s).
    pub frame_ms: u32,
    /// Also write the frame of this step as a PNG.
    pub png: Option<(u32, PathBuf)>,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            episode: None,
            run: 0,
            scenario: ScenarioConfig::default(),
            shield: ShieldConfig::default(),
            size: (1000, 330),
            frame_ms: 50,
            png: None,
        }
    }
}

/// What was drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderReport {
    pub episode: u32,
    /// Frames written: one per recorded step of the episode.
    pub frames: u32,
    /// Drawn from `/lkmrl/scene` (else from `/lkmrl/observation`).
    pub from_scene: bool,
    /// Every episode id the run has steps of.
    pub episodes: Vec<u32>,
    /// Simulator runs in the bag.
    pub runs: u32,
}

/// One step's scene as recorded.
enum StepInput {
    Scene(SceneMsg),
    Observation(Observation),
}

/// The messages of one episode, by step.
#[derive(Default)]
struct EpisodeMessages {
    scenes: BTreeMap<u32, SceneMsg>,
    observations: BTreeMap<u32, Observation>,
    commands: BTreeMap<u32, ControlCommand>,
    track_beliefs: BTreeMap<u32, PedestrianBeliefArray>,
    beliefs: BTreeMap<u32, PedestrianBelief>,
    last_status: Option<EpisodeStatus>,
}

impl EpisodeMessages {
    fn has_steps(&self) -> bool {
        !self.scenes.is_empty() || !self.observations.is_empty()
    }

    /// The steps to draw: the scenes when there are any, else the observations.
    fn inputs(&mut self) -> Vec<(u32, StepInput)> {
        if self.scenes.is_empty() {
            std::mem::take(&mut self.observations)
                .into_iter()
                .map(|(s, o)| (s, StepInput::Observation(o)))
                .collect()
        } else {
            std::mem::take(&mut self.scenes)
                .into_iter()
                .map(|(s, m)| (s, StepInput::Scene(m)))
                .collect()
        }
    }
}

/// The episodes of one recording, by episode id.
type Run = BTreeMap<u32, EpisodeMessages>;

/// Reads the bag in log-time order, split into runs: a bag can hold
/// several simulator runs whose episode ids start again at 0 (e.g.
/// `run_demo.sh`'s two blocks); a scene or observation of a step the
/// current run has already had starts the next run.
fn read_runs(bag_path: &Path) -> Result<Vec<Run>> {
    let bag = BagReader::open(bag_path)
        .with_context(|| format!("cannot read the bag {}", bag_path.display()))?;
    let [t_scene, t_obs, t_cmd, t_beliefs, t_bel, t_sta] = [
        LkTopic::Scene,
        LkTopic::Observation,
        LkTopic::ControlCommand,
        LkTopic::PedestrianBeliefs,
        LkTopic::PedestrianBelief,
        LkTopic::EpisodeStatus,
    ]
    .map(topic_name);
    if bag.connection(&t_scene).is_none() && bag.connection(&t_obs).is_none() {
        bail!(
            "{}: no {t_scene} or {t_obs} topic to draw (topics: {})",
            bag_path.display(),
            bag.connections()
                .iter()
                .map(|c| c.topic.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let topics: Vec<String> = [&t_scene, &t_obs, &t_cmd, &t_beliefs, &t_bel, &t_sta]
        .into_iter()
        .filter(|t| bag.connection(t).is_some())
        .cloned()
        .collect();
    let messages = bag
        .read_all_sorted(Some(&topics))
        .with_context(|| format!("cannot read the bag {}", bag_path.display()))?;
    let mut runs: Vec<Run> = vec![Run::new()];
    for (i, m) in messages.iter().enumerate() {
        let connection = &bag.connections()[m.connection];
        let topic = connection.topic.as_str();
        let index = i as u64 + 1;
        let decode_err = || format!("message {index} on {topic}");
        let run = runs.last_mut().expect("one run at least");
        if topic == t_scene {
            let s: SceneMsg = bag
                .decode(connection, &m.data, index)
                .with_context(decode_err)?;
            if run
                .get(&s.episode_id)
                .is_some_and(|e| e.scenes.contains_key(&s.step))
            {
                runs.push(Run::new());
            }
            let run = runs.last_mut().expect("one run at least");
            run.entry(s.episode_id)
                .or_default()
                .scenes
                .insert(s.step, s);
        } else if topic == t_obs {
            let o: Observation = bag
                .decode(connection, &m.data, index)
                .with_context(decode_err)?;
            if run
                .get(&o.episode_id)
                .is_some_and(|e| e.observations.contains_key(&o.step))
            {
                runs.push(Run::new());
            }
            let run = runs.last_mut().expect("one run at least");
            run.entry(o.episode_id)
                .or_default()
                .observations
                .insert(o.step, o);
        } else if topic == t_cmd {
            let c: ControlCommand = bag
                .decode(connection, &m.data, index)
                .with_context(decode_err)?;
            run.entry(c.episode_id)
                .or_default()
                .commands
                .insert(c.step, c);
        } else if topic == t_beliefs {
            let b: PedestrianBeliefArray = bag
                .decode(connection, &m.data, index)
                .with_context(decode_err)?;
            run.entry(b.episode_id)
                .or_default()
                .track_beliefs
                .insert(b.step, b);
        } else if topic == t_bel {
            let b: PedestrianBelief = bag
                .decode(connection, &m.data, index)
                .with_context(decode_err)?;
            run.entry(b.episode_id)
                .or_default()
                .beliefs
                .insert(b.step, b);
        } else if topic == t_sta {
            let s: EpisodeStatus = bag
                .decode(connection, &m.data, index)
                .with_context(decode_err)?;
            let e = run.entry(s.episode_id).or_default();
            if e.last_status.as_ref().is_none_or(|p| p.step <= s.step) {
                e.last_status = Some(s);
            }
        }
    }
    for run in &mut runs {
        run.retain(|_, e| e.has_steps());
    }
    runs.retain(|r| !r.is_empty());
    Ok(runs)
}

/// Draws one episode of the bag at `bag_path` into the GIF `out`;
/// `progress(done, total)` after each frame.
pub fn render(
    bag_path: &Path,
    out: &Path,
    opts: &RenderOptions,
    mut progress: impl FnMut(u64, u64),
) -> Result<RenderReport> {
    let mut runs = read_runs(bag_path)?;
    let run_count = runs.len() as u32;
    if opts.run >= run_count {
        bail!(
            "{}: no run {} (the bag holds {run_count} run{} of the simulator)",
            bag_path.display(),
            opts.run,
            if run_count == 1 { "" } else { "s" }
        );
    }
    let mut run = runs.swap_remove(opts.run as usize);
    drop(runs);
    let ids: Vec<u32> = run.keys().copied().collect();
    let id = match opts.episode {
        Some(e) => e,
        None => ids[0],
    };
    let Some(mut ep) = run.remove(&id) else {
        bail!(
            "{}: no episode {id} in run {} (episodes: {})",
            bag_path.display(),
            opts.run,
            list(&ids)
        );
    };
    drop(run);
    let inputs = ep.inputs();
    let from_scene = matches!(inputs.first(), Some((_, StepInput::Scene(_))));
    let total = inputs.len() as u64;
    let mut painter = Painter::new(opts)?;
    let (w, h) = opts.size;
    let gif = BitMapBackend::gif(out, (w, h), opts.frame_ms)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", out.display()))?
        .into_drawing_area();
    for (n, (step, input)) in inputs.iter().enumerate() {
        painter
            .load(id, *step, input, &ep)
            .with_context(|| format!("episode {id} step {step}"))?;
        painter
            .draw(&gif, n as u32, total as u32)
            .map_err(draw_err(out))?;
        gif.present().map_err(draw_err(out))?;
        if let Some((png_step, png_path)) = &opts.png {
            if png_step == step {
                let png = BitMapBackend::new(png_path, (w, h)).into_drawing_area();
                painter
                    .draw(&png, n as u32, total as u32)
                    .map_err(draw_err(png_path))?;
                png.present().map_err(draw_err(png_path))?;
            }
        }
        progress(n as u64 + 1, total);
    }
    if let Some((png_step, png_path)) = &opts.png {
        if !inputs.iter().any(|(s, _)| s == png_step) {
            bail!(
                "--png-step {png_step}: episode {id} has no such step (steps {}..={}); {} not written",
                inputs.first().map_or(0, |(s, _)| *s),
                inputs.last().map_or(0, |(s, _)| *s),
                png_path.display()
            );
        }
    }
    Ok(RenderReport {
        episode: id,
        frames: total as u32,
        from_scene,
        episodes: ids,
        runs: run_count,
    })
}

fn list(ids: &[u32]) -> String {
    if ids.is_empty() {
        return "none".into();
    }
    ids.iter()
        .map(u32::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}

fn draw_err<E: std::fmt::Debug>(path: &Path) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("cannot draw {}: {e:?}", path.display())
}

const ROAD: RGBColor = RGBColor(190, 190, 190);
const SIDEWALK: RGBColor = RGBColor(232, 228, 220);
const OCCLUDER: RGBColor = RGBColor(70, 70, 80);
const ZONE: RGBColor = RGBColor(255, 140, 0);
const PHANTOM: RGBColor = RGBColor(150, 60, 200);
const HIDDEN: RGBColor = RGBColor(110, 110, 110);
const NO_BELIEF: RGBColor = RGBColor(160, 160, 160);

/// A colour of the policy node's markers (`lkmrl_nodes::markers`), so that
/// the GIF and RViz / Foxglove agree.
fn plot_color(c: lkmrl_msgs::std_msgs::ColorRGBA) -> RGBColor {
    let byte = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    RGBColor(byte(c.r), byte(c.g), byte(c.b))
}

/// The colour of a pedestrian type (a hypothesis name).
fn type_color(hypothesis: &str) -> RGBColor {
    plot_color(lkmrl_nodes::markers::type_color(hypothesis))
}

/// The colour of a command.
fn action_color(action: Action) -> RGBColor {
    plot_color(lkmrl_nodes::markers::action_color(Some(action)))
}

/// A track's belief as drawn: most likely type and its probability.
#[derive(Debug, Clone, Default)]
struct TrackLabel {
    track: u32,
    most_likely: String,
    probability: f32,
    entropy: f32,
    seen: bool,
}

/// Holds one frame's state; every buffer is reused from frame to frame.
struct Painter {
    cfg: ScenarioConfig,
    envelope: Envelope,
    shield: Shield,
    tracker: SceneTracker,
    snapshot: SceneSnapshot,
    view: SceneView,
    reach: ReachSet,
    labels: Vec<TrackLabel>,
    command: Option<ControlCommand>,
    status: Option<EpisodeStatus>,
    episode: u32,
    step: u32,
    text: String,
    /// Road window drawn, m: x and y ranges.
    x_range: (f32, f32),
    y_range: (f32, f32),
}

impl Painter {
    fn new(opts: &RenderOptions) -> Result<Self> {
        let cfg = opts.scenario.clone();
        let shield = Shield::new(&cfg, opts.shield.clone()).context("shield settings")?;
        let envelope = shield.envelope().clone();
        let (c, p) = (&cfg.car, &cfg.pedestrian);
        let x_range = (c.start_x.min(c.destination_x) - 6.0, c.destination_x + 8.0);
        let y_range = (p.start_y.min(p.goal_y) - 1.2, p.start_y.max(p.goal_y) + 1.2);
        Ok(Self {
            cfg,
            envelope,
            shield,
            tracker: SceneTracker::new(),
            snapshot: SceneSnapshot::default(),
            view: SceneView::with_capacity(),
            reach: ReachSet::new(),
            labels: Vec::new(),
            command: None,
            status: None,
            episode: 0,
            step: 0,
            text: String::with_capacity(256),
            x_range,
            y_range,
        })
    }

    /// Takes step `step` of episode `episode`: the scene, the shield's
    /// reach after the recorded command, the beliefs.
    fn load(
        &mut self,
        episode: u32,
        step: u32,
        input: &StepInput,
        ep: &EpisodeMessages,
    ) -> Result<()> {
        self.episode = episode;
        self.step = step;
        self.command = ep.commands.get(&step).cloned();
        let action = self
            .command
            .as_ref()
            .and_then(|c| Action::from_code(c.action))
            .unwrap_or(Action::Decelerate);
        match input {
            StepInput::Scene(msg) => {
                read_scene(msg, &self.cfg, &mut self.snapshot).map_err(|f| {
                    anyhow::anyhow!("scene refused: {f} (render with the recording's --scenario)")
                })?;
                let view = self.tracker.update(&self.cfg, &self.snapshot);
                self.view.clone_from(view);
            }
            StepInput::Observation(o) => {
                let values = o.values();
                self.view.set_from_observation(&self.cfg, &values);
                snapshot_of_view(&self.cfg, &self.view, episode, step, &mut self.snapshot);
            }
        }
        self.shield.filter(step, &self.view, action);
        self.reach = ReachSet::new();
        // An assumption violation leaves the set partly filled: drawn as it is.
        let _ = self.shield.reach(&self.view, &mut self.reach);
        self.labels.clear();
        if let Some(b) = ep.track_beliefs.get(&step) {
            for t in &b.beliefs {
                self.labels.push(label(
                    t.track_id,
                    &t.hypotheses,
                    &t.probabilities,
                    &t.most_likely,
                    t.entropy,
                    t.seen,
                ));
            }
        } else if let (StepInput::Observation(_), Some(b)) = (input, ep.beliefs.get(&step)) {
            self.labels.push(label(
                0,
                &b.hypotheses,
                &b.probabilities,
                &b.most_likely,
                b.entropy,
                true,
            ));
        }
        self.status = ep.last_status.clone().filter(|s| s.step <= step + 1);
        Ok(())
    }

    fn label_of(&self, track: u32) -> Option<&TrackLabel> {
        self.labels.iter().find(|l| l.track == track)
    }

    /// Draws the loaded step on `area` (frame `n` of `total`).
    fn draw<DB: DrawingBackend>(
        &mut self,
        area: &DrawingArea<DB, Shift>,
        n: u32,
        total: u32,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        area.fill(&WHITE)?;
        let (w, h) = area.dim_in_pixel();
        let scale = (w as f32 - 20.0) / (self.x_range.1 - self.x_range.0);
        let road_h = ((self.y_range.1 - self.y_range.0) * scale).ceil() as u32;
        let (road_area, text_area) = area.split_vertically(road_h.min(h) + 28);
        let road_area = road_area.margin(24, 4, 10, 10);
        let mut chart = ChartBuilder::on(&road_area).build_cartesian_2d(
            self.x_range.0..self.x_range.1,
            self.y_range.0..self.y_range.1,
        )?;
        let px = |m: f32| (m * scale).round().max(2.0) as i32;
        let c = &self.cfg.car;
        let p = &self.cfg.pedestrian;
        let (near, far) = (p.start_y.min(p.goal_y), p.start_y.max(p.goal_y));
        let (x0, x1) = self.x_range;
        let (y0, y1) = self.y_range;
        chart.draw_series([
            Rectangle::new([(x0, y0), (x1, y1)], SIDEWALK.filled()),
            Rectangle::new([(x0, near), (x1, far)], ROAD.filled()),
        ])?;
        // Lane lines: the car's lane's edges, dashed.
        let half_lane = 0.5 * self.cfg.road.lane_width;
        for y in [c.lane_center_y - half_lane, c.lane_center_y + half_lane] {
            if y > near && y < far {
                chart.draw_series(DashedLineSeries::new(
                    [(x0, y), (x1, y)],
                    10,
                    8,
                    WHITE.stroke_width(2),
                ))?;
            }
        }
        chart.draw_series([PathElement::new(
            [(c.destination_x, near), (c.destination_x, far)],
            RGBColor(0, 120, 0).stroke_width(3),
        )])?;
        for o in &self.snapshot.occluders {
            chart.draw_series([Rectangle::new(
                [(o.x_min, o.y_min), (o.x_max, o.y_max)],
                OCCLUDER.filled(),
            )])?;
        }
        // What the shield keeps clear of: conflict zones on the lane, and
        // each pedestrian's (or phantom's) reachable box.
        let half_w = 0.5 * c.width;
        let lane = (c.lane_center_y - half_w, c.lane_center_y + half_w);
        let phantoms = self.reach.len() - self.reach.phantoms().len();
        for (i, r) in self.reach.as_slice().iter().enumerate() {
            let color = if i >= phantoms { PHANTOM } else { ZONE };
            let (z_lo, z_hi) = r.zone();
            chart.draw_series([Rectangle::new(
                [(z_lo, lane.0), (z_hi, lane.1)],
                color.mix(0.18).filled(),
            )])?;
            let RoadBox {
                x_lo,
                x_hi,
                y_lo,
                y_hi,
            } = self.envelope.footprint(r);
            chart.draw_series([Rectangle::new(
                [(x_lo, y_lo - 0.05), (x_hi, y_hi + 0.05)],
                color.mix(0.9).stroke_width(2),
            )])?;
        }
        // The ego car, coloured by the command answering this step, and
        // where it would stop braking from now.
        let action = self
            .command
            .as_ref()
            .and_then(|c| Action::from_code(c.action));
        let car_color = action.map_or(NO_BELIEF, action_color);
        let car_x = self.snapshot.car_x;
        let stop_x = self.envelope.stopping_x(&lkmrl_sim::CarPoint {
            x: car_x,
            speed: self.snapshot.car_speed,
        });
        let hl = 0.5 * c.length;
        chart.draw_series(DashedLineSeries::new(
            [
                (stop_x - hl, lane.0),
                (stop_x + hl, lane.0),
                (stop_x + hl, lane.1),
                (stop_x - hl, lane.1),
                (stop_x - hl, lane.0),
            ],
            5,
            4,
            RED.stroke_width(1),
        ))?;
        chart.draw_series([
            Rectangle::new(
                [(car_x - hl, lane.0), (car_x + hl, lane.1)],
                RGBColor(40, 80, 170).filled(),
            ),
            Rectangle::new(
                [(car_x - hl, lane.0), (car_x + hl, lane.1)],
                car_color.stroke_width(4),
            ),
        ])?;
        // Pedestrians: filled in their most likely type's colour, hollow
        // when hidden from the car; velocity over the next second.
        let font = ("sans-serif", 14).into_font();
        for ped in &self.snapshot.pedestrians {
            let color = match self.label_of(ped.track) {
                Some(l) => type_color(&l.most_likely),
                None => NO_BELIEF,
            };
            let (vx, vy) = velocity(ped);
            chart.draw_series([PathElement::new(
                [(ped.x, ped.y), (ped.x + vx, ped.y + vy)],
                BLACK.stroke_width(2),
            )])?;
            let r = px(ped.radius);
            if ped.observed {
                chart.draw_series([Circle::new((ped.x, ped.y), r, color.filled())])?;
            } else {
                chart.draw_series([Circle::new((ped.x, ped.y), r, HIDDEN.stroke_width(2))])?;
            }
            self.text.clear();
            let _ = write!(self.text, "#{}", ped.track);
            chart.plotting_area().draw(&Text::new(
                self.text.as_str(),
                (ped.x + ped.radius + 0.2, ped.y + ped.radius + 0.9),
                font.clone(),
            ))?;
        }
        // Header line above the road.
        self.text.clear();
        let _ = write!(
            self.text,
            "episode {}  step {}  ({}/{} frames, t = {:.2} s)   car x = {:.1} m  v = {:.2} m/s   stop at x = {:.1} m",
            self.episode,
            self.step,
            n + 1,
            total,
            self.step as f32 * self.cfg.dt,
            car_x,
            self.snapshot.car_speed,
            stop_x
        );
        area.draw(&Text::new(
            self.text.as_str(),
            (10, 4),
            ("sans-serif", 16).into_font(),
        ))?;
        self.draw_text(&text_area)
    }

    /// The command and the beliefs below the road.
    fn draw_text<DB: DrawingBackend>(
        &mut self,
        area: &DrawingArea<DB, Shift>,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        let font = ("sans-serif", 15).into_font();
        let mut y = 4;
        self.text.clear();
        let mut color = BLACK;
        match &self.command {
            Some(cmd) => {
                let name = |code: i8| Action::from_code(code).map_or("?", |a| a.car_command_name());
                color = Action::from_code(cmd.action).map_or(BLACK, action_color);
                let p = cmd.action_probabilities;
                let _ = write!(
                    self.text,
                    "command {}   policy proposed {}   p(brake, cruise, accelerate) = ({:.2}, {:.2}, {:.2})   COLA updates {}",
                    name(cmd.action),
                    name(cmd.proposed_action),
                    p[0],
                    p[1],
                    p[2],
                    cmd.cola_updates
                );
            }
            None => {
                let _ = write!(self.text, "no command recorded for this step");
            }
        }
        area.draw(&Text::new(
            self.text.as_str(),
            (10, y),
            font.clone().color(&color),
        ))?;
        y += 20;
        self.text.clear();
        if let Some(cmd) = &self.command {
            if cmd.safety_override || !cmd.override_reason.is_empty() {
                let _ = write!(self.text, "override: ");
                push_clipped(&mut self.text, &cmd.override_reason, 125);
            }
        }
        if let Some(s) = self
            .status
            .as_ref()
            .filter(|s| s.outcome != EpisodeStatus::RUNNING)
        {
            if !self.text.is_empty() {
                self.text.push_str("   ");
            }
            let outcome = match s.outcome {
                EpisodeStatus::COLLISION => "COLLISION",
                EpisodeStatus::ARRIVED => "ARRIVED",
                EpisodeStatus::TIMEOUT => "TIMEOUT",
                _ => "?",
            };
            let _ = write!(self.text, "episode ends: {outcome}");
        }
        area.draw(&Text::new(
            self.text.as_str(),
            (10, y),
            font.clone().color(&RED),
        ))?;
        y += 22;
        if self.labels.is_empty() {
            area.draw(&Text::new(
                "no belief recorded for this step",
                (10, y),
                font.clone(),
            ))?;
        }
        for (i, l) in self.labels.iter().enumerate() {
            let (col, row) = ((i % 2) as i32, (i / 2) as i32);
            let (x, yy) = (10 + col * 490, y + row * 20);
            area.draw(&Circle::new(
                (x + 6, yy + 8),
                6,
                type_color(&l.most_likely).filled(),
            ))?;
            self.text.clear();
            let _ = write!(
                self.text,
                "track #{}: {} {:.2}  (entropy {:.2} nats){}",
                l.track,
                l.most_likely,
                l.probability,
                l.entropy,
                if l.seen { "" } else { "  unseen, kept" }
            );
            area.draw(&Text::new(self.text.as_str(), (x + 18, yy), font.clone()))?;
        }
        Ok(())
    }
}

/// `text` += at most `max` characters of `s` (an ellipsis when cut).
fn push_clipped(text: &mut String, s: &str, max: usize) {
    match s.char_indices().nth(max) {
        None => text.push_str(s),
        Some((cut, _)) => {
            text.push_str(&s[..cut]);
            text.push('…');
        }
    }
}

fn label(
    track: u32,
    hypotheses: &[String],
    probabilities: &[f32],
    most_likely: &str,
    entropy: f32,
    seen: bool,
) -> TrackLabel {
    let probability = hypotheses
        .iter()
        .position(|h| h == most_likely)
        .and_then(|i| probabilities.get(i).copied())
        .unwrap_or(f32::NAN);
    TrackLabel {
        track,
        most_likely: most_likely.to_string(),
        probability,
        entropy,
        seen,
    }
}

/// A snapshot pedestrian's velocity in the road frame, m/s.
fn velocity(p: &SnapshotPedestrian) -> (f32, f32) {
    let v = p.motion.sign() * p.speed;
    if p.motion.is_crossing() {
        (0.0, v)
    } else {
        (v, 0.0)
    }
}

/// The snapshot a single-pedestrian view stands for (the SPEC pedestrian,
/// no occluders), for drawing.
fn snapshot_of_view(
    cfg: &ScenarioConfig,
    view: &SceneView,
    episode: u32,
    step: u32,
    out: &mut SceneSnapshot,
) {
    out.episode = episode;
    out.step = step;
    out.car_x = cfg.car.destination_x - view.car.distance;
    out.car_speed = view.car.speed;
    out.car_action = view.car.action;
    out.occluders.clear();
    out.pedestrians.clear();
    for p in &view.pedestrians {
        let (x, y) = match p.motion {
            Motion::Crossing { from, .. } => {
                let (_, goal) = lkmrl_sim::view::crossing_curbs(cfg, from);
                (p.now.line, p.motion.sign() * (goal - p.now.position))
            }
            Motion::Along { .. } => (p.motion.sign() * p.now.position, p.now.line),
        };
        out.pedestrians.push(SnapshotPedestrian {
            track: p.track,
            motion: p.motion,
            radius: p.radius,
            x,
            y,
            speed: p.now.speed,
            action: p.now.action,
            observed: true,
        });
    }
}
