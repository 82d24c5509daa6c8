//! Independent jobs (evaluation episodes, protocol tests, buffer episodes)
//! on a few scoped threads, results in job order: the one fan-out of the
//! trainer's evaluators.

use anyhow::Result;
use std::ops::Range;

/// Threads an evaluation uses (this project's machines have 2 cores).
pub const THREADS: usize = 2;

/// Runs the jobs of `jobs` on `threads` scoped threads (the `t`-th job of
/// the range on thread `t % threads`), each thread with its own state made
/// by `setup`, and returns the results in job order, so they do not depend
/// on the thread count. The first error of a thread, or its panic (named
/// `what`), is the error.
pub fn run_jobs<S, R: Send>(
    threads: usize,
    jobs: Range<usize>,
    what: &str,
    setup: impl Fn() -> Result<S> + Sync,
    run: impl Fn(&mut S, usize) -> Result<R> + Sync,
) -> Result<Vec<R>> {
    let threads = threads.max(1);
    let parts: Vec<Result<Vec<(usize, R)>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (setup, run, jobs) = (&setup, &run, jobs.clone());
                scope.spawn(move || -> Result<Vec<(usize, R)>> {
                    let mut state = setup()?;
                    jobs.skip(t)
                        .step_by(threads)
                        .map(|j| Ok((j, run(&mut state, j)?)))
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a {what} thread panicked")))
            })
            .collect()
    });
    let mut all = Vec::with_capacity(jobs.len());
    for p in parts {
        all.extend(p?);
    }
    all.sort_by_key(|(j, _)| *j);
    Ok(all.into_iter().map(|(_, r)| r).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_in_job_order_with_per_thread_state_and_errors_surface() {
        let squares = run_jobs(
            3,
            5..17,
            "test",
            || Ok(0usize),
            |calls, j| {
                *calls += 1;
                Ok((j * j, *calls))
            },
        )
        .unwrap();
        assert_eq!(
            squares.iter().map(|r| r.0).collect::<Vec<_>>(),
            (5..17).map(|j| j * j).collect::<Vec<_>>()
        );
        // Job 5 + t is thread t's first: each thread counts its own calls.
        assert_eq!(
            squares.iter().map(|r| r.1).collect::<Vec<_>>()[..4],
            [1, 1, 1, 2]
        );
        let err = run_jobs(
            2,
            0..10,
            "test",
            || Ok(()),
            |_, j| {
                anyhow::ensure!(j != 7, "job {j} failed");
                Ok(j)
            },
        )
        .unwrap_err();
        assert_eq!(err.to_string(), "job 7 failed");
        let err = run_jobs(
            2,
            0..4,
            "test",
            || Ok(()),
            |_, j| {
                assert_ne!(j, 2, "deliberate");
                Ok(j)
            },
        )
        .unwrap_err();
        assert_eq!(err.to_string(), "a test thread panicked");
    }
}
