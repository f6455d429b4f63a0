//! Independent jobs spread over scoped threads, with their results in job
//! order (so an outcome never depends on the thread count).

use std::sync::atomic::{AtomicUsize, Ordering};

/// A worker thread of [`map_indexed`] panicked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct WorkerPanicked;

/// `[f(0), f(1), .., f(count - 1)]`, computed on up to `threads` threads:
/// the caller's and `threads - 1` scoped ones, each taking the next job
/// not yet taken (jobs of unequal cost balance themselves). One thread, or
/// one job, runs them in order on the caller's thread. A panic in the
/// caller's share propagates; one in a worker's is [`WorkerPanicked`].
pub(crate) fn map_indexed<T, F>(
    count: usize,
    threads: usize,
    f: F,
) -> Result<Vec<T>, WorkerPanicked>
where
    T: Send,
    F: Fn(usize) -> T + Sync,
{
    let threads = threads.clamp(1, count.max(1));
    if threads == 1 {
        return Ok((0..count).map(f).collect());
    }
    let next = AtomicUsize::new(0);
    let work = || {
        let mut done = Vec::new();
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= count {
                return done;
            }
            done.push((i, f(i)));
        }
    };
    let mut all: Vec<(usize, T)> = std::thread::scope(|s| {
        let handles: Vec<_> = (1..threads).map(|_| s.spawn(work)).collect();
        let mut all = work();
        let mut panicked = false;
        for h in handles {
            match h.join() {
                Ok(v) => all.extend(v),
                Err(_) => panicked = true,
            }
        }
        if panicked {
            Err(WorkerPanicked)
        } else {
            Ok(all)
        }
    })?;
    all.sort_unstable_by_key(|(i, _)| *i);
    Ok(all.into_iter().map(|(_, v)| v).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_are_in_job_order_for_any_thread_count() {
        for threads in [1, 2, 3, 8, 20] {
            for count in [0, 1, 2, 7] {
                let got = map_indexed(count, threads, |i| i * i).unwrap_or_default();
                let want: Vec<usize> = (0..count).map(|i| i * i).collect();
                assert_eq!(got, want, "threads {threads}, count {count}");
            }
        }
    }

    #[test]
    fn a_worker_panic_is_reported() {
        // The caller's job waits at the barrier until a worker has taken
        // the other job, so the worker's panic is certain.
        let caller = std::thread::current().id();
        let barrier = std::sync::Barrier::new(2);
        let r = map_indexed(2, 2, |i| {
            barrier.wait();
            assert_eq!(std::thread::current().id(), caller, "job {i} on a worker");
            i
        });
        assert_eq!(r, Err(WorkerPanicked));
    }
}
