//! Logging: `tracing` to stdout, and the same lines (ours, INFO and above)
//! to `/rosout` as `rcl_interfaces/msg/Log` once the node exists.
//!
//! ros2-client has rosout support (a `Log` writer per node, the `rosout!`
//! macro); this layer feeds it from ordinary `tracing` calls so one
//! `tracing::warn!` reaches both. The `log` records of rustdds and
//! ros2-client go through `tracing-log` to stdout only.

use ros2_client::{rosout::RosoutRaw, Log, Node, Publisher};
use std::cell::Cell;
use std::fmt::Write as _;
use std::io::IsTerminal;
use std::sync::{Arc, Mutex};
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::{Context, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

/// Crates whose events go to /rosout (ours).
const ROSOUT_TARGET_PREFIX: &str = "lkmrl";

/// Filter always added to the user's: rustdds warns per datagram over
/// 1500 B and is chatty at info.
const QUIET: &str = "rustdds=warn,ros2_client=warn,rustdds::network::udp_sender=error";

struct RosoutSink {
    writer: Arc<Option<Publisher<Log>>>,
    logger_name: String,
}

/// Connects the global log to a node's /rosout writer, once it exists.
#[derive(Clone, Default)]
pub struct RosoutHandle {
    sink: Arc<Mutex<Option<RosoutSink>>>,
}

impl RosoutHandle {
    /// From now on INFO+ lines of our crates are also published on /rosout
    /// under `logger_name` (e.g. `lkmrl.policy`).
    pub fn attach(&self, node: &Node, logger_name: &str) {
        *self.sink.lock().unwrap_or_else(|e| e.into_inner()) = Some(RosoutSink {
            writer: node.rosout_writer(),
            logger_name: logger_name.to_string(),
        });
    }

    /// Stops publishing on /rosout and releases the writer (call before the
    /// node is dropped, so the DDS participant can shut down cleanly).
    pub fn detach(&self) {
        *self.sink.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

thread_local! {
    static IN_ROSOUT: Cell<bool> = const { Cell::new(false) };
}

struct RosoutLayer {
    handle: RosoutHandle,
}

#[derive(Default)]
struct MessageVisitor {
    message: String,
    fields: String,
}

impl Visit for MessageVisitor {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.message, "{value:?}");
        } else {
            let _ = write!(self.fields, " {}={value:?}", field.name());
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.message.push_str(value);
        } else {
            let _ = write!(self.fields, " {}={value}", field.name());
        }
    }
}

impl<S: Subscriber> Layer<S> for RosoutLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        if *meta.level() > Level::INFO || !meta.target().starts_with(ROSOUT_TARGET_PREFIX) {
            return;
        }
        if IN_ROSOUT.with(|f| f.replace(true)) {
            return;
        }
        let guard = self.handle.sink.lock().unwrap_or_else(|e| e.into_inner());
        let Some((writer, sink)) = guard
            .as_ref()
            .and_then(|sink| sink.writer.as_ref().as_ref().map(|w| (w, sink)))
        else {
            IN_ROSOUT.with(|f| f.set(false));
            return;
        };
        let mut v = MessageVisitor::default();
        event.record(&mut v);
        let level = match *meta.level() {
            Level::ERROR => Log::ERROR,
            Level::WARN => Log::WARN,
            _ => Log::INFO,
        };
        let _ = writer.publish(Log {
            stamp: ros2_client::builtin_interfaces::Time::now(),
            level,
            name: sink.logger_name.clone(),
            msg: format!("{}{}", v.message, v.fields),
            file: meta.file().unwrap_or("").to_string(),
            function: meta.target().to_string(),
            line: meta.line().unwrap_or(0),
        });
        IN_ROSOUT.with(|f| f.set(false));
    }
}

/// Installs the global subscriber: stdout (filter from `$RUST_LOG`, else
/// `default_filter`) plus the /rosout layer. Returns the handle to attach
/// the node to. Safe to call once per process; later calls only return a
/// detached handle.
pub fn init(default_filter: &str) -> RosoutHandle {
    let handle = RosoutHandle::default();
    let user = std::env::var("RUST_LOG")
        .ok()
        .filter(|s| !s.trim().is_empty())
        .unwrap_or_else(|| default_filter.to_string());
    let filter = EnvFilter::try_new(format!("{QUIET},{user}"))
        .or_else(|_| EnvFilter::try_new(format!("{QUIET},info")))
        .expect("the fallback filter is valid");
    let stdout = tracing_subscriber::fmt::layer()
        .with_target(false)
        .with_ansi(std::io::stdout().is_terminal())
        .with_writer(std::io::stdout)
        .with_filter(filter);
    let rosout = RosoutLayer {
        handle: handle.clone(),
    }
    .with_filter(Targets::new().with_target(ROSOUT_TARGET_PREFIX, Level::INFO));
    let _ = tracing_subscriber::registry()
        .with(stdout)
        .with(rosout)
        .try_init();
    handle
}

/// A rate limit for log lines about bad input: a flood of malformed
/// messages must not flood the log (or /rosout), but none goes unsaid —
/// the lines held back are counted and the next line let through says how
/// many.
#[derive(Debug, Clone)]
pub struct LogBudget {
    per_window: u32,
    window: std::time::Duration,
    window_start: Option<std::time::Instant>,
    used: u32,
    held_back: u64,
}

impl LogBudget {
    /// At most `per_second` lines per second.
    pub fn per_second(per_second: u32) -> Self {
        Self {
            per_window: per_second.max(1),
            window: std::time::Duration::from_secs(1),
            window_start: None,
            used: 0,
            held_back: 0,
        }
    }

    /// A warning about bad input, if the budget allows it now.
    pub fn warn(&mut self, line: std::fmt::Arguments<'_>) {
        if let Some(more) = self.allow(std::time::Instant::now()) {
            tracing::warn!("{line}{more}");
        }
    }

    /// `Some(suffix)` when a line may be written now (the suffix names the
    /// lines held back since the last one, or is empty); `None` to hold it.
    pub fn allow(&mut self, now: std::time::Instant) -> Option<String> {
        if self
            .window_start
            .is_none_or(|start| now.duration_since(start) >= self.window)
        {
            self.window_start = Some(now);
            self.used = 0;
        }
        if self.used >= self.per_window {
            self.held_back += 1;
            return None;
        }
        self.used += 1;
        let held = std::mem::take(&mut self.held_back);
        Some(if held == 0 {
            String::new()
        } else {
            format!(" ({held} similar lines held back before this one)")
        })
    }
}

/// Writes `line` at `level` (tracing's macros take the level statically).
pub fn log_at(level: tracing::Level, line: &str) {
    match level {
        tracing::Level::ERROR => tracing::error!("{line}"),
        tracing::Level::WARN => tracing::warn!("{line}"),
        tracing::Level::INFO => tracing::info!("{line}"),
        _ => tracing::debug!("{line}"),
    }
}

/// The episode ids a node's inputs start: an id that is not the next one
/// (a restarted or a second simulator, lost episodes) is said, rate-limited
/// like bad input; the next one is a debug line. `reset` names what the
/// node resets on a new episode.
#[derive(Debug, Clone)]
pub struct EpisodeLog {
    last: Option<u32>,
    reset: &'static str,
}

impl EpisodeLog {
    pub fn new(reset: &'static str) -> Self {
        Self { last: None, reset }
    }

    /// A new episode started (the same id again — both input topics start
    /// it, or a restart that reuses it — is a debug line).
    pub fn started(&mut self, episode: u32, budget: &mut LogBudget) {
        let reset = self.reset;
        match self.last {
            Some(prev) if episode != prev && episode != prev.wrapping_add(1) => {
                if let Some(more) = budget.allow(std::time::Instant::now()) {
                    tracing::info!(
                        "episode id {episode} after {prev} (not the next one): new episode, \
                         {reset}{more}"
                    );
                }
            }
            _ => tracing::debug!("episode {episode}: {reset}"),
        }
        self.last = Some(episode);
    }
}

#[cfg(test)]
mod tests {
    use super::LogBudget;
    use std::time::{Duration, Instant};

    #[test]
    fn budget_holds_back_and_then_says_how_many() {
        let mut b = LogBudget::per_second(2);
        let t0 = Instant::now();
        assert_eq!(b.allow(t0).as_deref(), Some(""));
        assert_eq!(b.allow(t0).as_deref(), Some(""));
        for _ in 0..5 {
            assert!(b.allow(t0 + Duration::from_millis(500)).is_none());
        }
        let next = b.allow(t0 + Duration::from_millis(1000)).unwrap();
        assert!(next.contains("5 similar lines held back"), "{next}");
        assert_eq!(
            b.allow(t0 + Duration::from_millis(1001)).as_deref(),
            Some("")
        );
    }
}
