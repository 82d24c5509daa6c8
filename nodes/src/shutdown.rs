//! SIGINT / SIGTERM handling: the first signal asks the node's loop to stop
//! (it then publishes what it must, e.g. the final `episode_status`, and
//! drops its DDS entities so peers see it leave); a second signal exits at
//! once with code 130.

use smol::channel::{bounded, Receiver};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// Resolves when a stop was requested.
#[derive(Clone)]
pub struct Shutdown {
    rx: Receiver<()>,
    count: Arc<AtomicUsize>,
}

impl Shutdown {
    /// Installs the process-wide handler (once per process).
    pub fn install() -> anyhow::Result<Shutdown> {
        let (tx, rx) = bounded::<()>(1);
        let count = Arc::new(AtomicUsize::new(0));
        let c = Arc::clone(&count);
        ctrlc::set_handler(move || {
            if c.fetch_add(1, Ordering::SeqCst) >= 1 {
                eprintln!("second stop signal: exiting immediately");
                std::process::exit(130);
            }
            // Closing the channel wakes every waiter, now and later.
            tx.close();
        })
        .map_err(|e| anyhow::anyhow!("cannot install the SIGINT/SIGTERM handler: {e}"))?;
        Ok(Shutdown { rx, count })
    }

    /// A handle that never fires (tests, embedding).
    pub fn never() -> Shutdown {
        let (tx, rx) = bounded::<()>(1);
        std::mem::forget(tx);
        Shutdown {
            rx,
            count: Arc::new(AtomicUsize::new(0)),
        }
    }

    /// Waits for the stop request.
    pub async fn wait(&self) {
        let _ = self.rx.recv().await;
    }

    /// True once a stop was requested.
    pub fn requested(&self) -> bool {
        self.count.load(Ordering::SeqCst) > 0 || self.rx.is_closed()
    }
}
