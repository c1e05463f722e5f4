//! The engine's rayon pool.

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

/// A named rayon pool. Kernels called inside [`ThreadPool::install`] split
/// their work over this pool's threads.
pub struct ThreadPool {
    inner: rayon::ThreadPool,
}

impl ThreadPool {
    /// A pool of `num_threads` threads (`0` means [`default_num_threads`]).
    pub fn new(num_threads: usize) -> Result<Self, String> {
        let n = if num_threads == 0 { default_num_threads() } else { num_threads };
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|i| format!("avblip-{i}"))
            .build()
            .map(|inner| ThreadPool { inner })
            .map_err(|e| format!("cannot start a pool of {n} threads: {e}"))
    }

    /// Runs `op` with this pool as the current rayon pool. Do not nest.
    pub fn install<R: Send>(&self, op: impl FnOnce() -> R + Send) -> R {
        self.inner.install(op)
    }

    /// Number of threads in the pool.
    pub fn num_threads(&self) -> usize {
        self.inner.current_num_threads()
    }
}

/// The default thread count: `AVBLIP_NUM_THREADS` if set to a positive
/// integer, else the number of physical cores.
pub fn default_num_threads() -> usize {
    std::env::var("AVBLIP_NUM_THREADS")
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(physical_cores)
}

/// Physical cores, read from `/proc/cpuinfo` (distinct `physical id`/`core id`
/// pairs) on Linux; logical CPUs elsewhere or when that cannot be read.
pub fn physical_cores() -> usize {
    static CORES: OnceLock<usize> = OnceLock::new();
    *CORES.get_or_init(|| {
        let logical = std::thread::available_parallelism().map_or(1, |n| n.get());
        let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
            return logical;
        };
        let mut cores = std::collections::HashSet::new();
        let (mut phys, mut core) = (None, None);
        for line in info.lines().chain(std::iter::once("")) {
            let mut kv = line.splitn(2, ':').map(str::trim);
            match (kv.next(), kv.next()) {
                (Some("physical id"), Some(v)) => phys = Some(v.to_string()),
                (Some("core id"), Some(v)) => core = Some(v.to_string()),
                (Some(""), None) => {
                    if let (Some(p), Some(c)) = (phys.take(), core.take()) {
                        cores.insert((p, c));
                    }
                }
                _ => {}
            }
        }
        // Containers may expose fewer CPUs than the package has cores.
        if cores.is_empty() { logical } else { cores.len().min(logical) }
    })
}

/// Idle polls (each a look at the pool's queues and a spin hint, well under
/// a microsecond) before a [`busy_workers`] poller also yields its core to
/// the OS between polls.
const SPIN_POLLS: u32 = 1 << 12;

/// Workers polling in [`busy_workers`] right now.
static POLLING: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Whether this thread runs a [`busy_workers`] operation (as its owner,
    /// or as one of its pollers).
    static BUSY: Cell<bool> = const { Cell::new(false) };
}

/// Runs `op` on the current rayon worker while every other worker of the
/// pool polls for work (`rayon::yield_now`) instead of going to sleep.
///
/// A model forward is hundreds of parallel regions (one per matrix product
/// or attention) with short serial steps between them (layer norms,
/// residuals, GELU). An idle rayon worker goes to sleep after a few rounds
/// of looking for work, and waking it at the next region is a futex call
/// and a context switch: in the Q-former (12 layers, 32 queries, 2 threads)
/// that was about a fifth of the time. Polling costs the other cores for
/// the duration of `op`, as ggml's and llama.cpp's spinning thread pools do.
///
/// Which worker runs which task does not change any result: tasks are
/// split by the shape only. Nested calls, calls outside a pool and 1-thread
/// pools just run `op`. The pollers stop when `op` returns or unwinds.
pub fn busy_workers<R>(op: impl FnOnce() -> R) -> R {
    let (Some(owner), n) = (rayon::current_thread_index(), rayon::current_num_threads()) else {
        return op();
    };
    if n < 2 || BUSY.get() {
        return op();
    }
    /// Marks the owner busy, and releases the pollers on drop (also when
    /// `op` panics).
    struct Done(Arc<AtomicBool>);
    impl Drop for Done {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
            BUSY.set(false);
        }
    }
    let done = Done(Arc::new(AtomicBool::new(false)));
    BUSY.set(true);
    for _ in 1..n {
        let done = done.0.clone();
        rayon::spawn(move || {
            // Popped by the owner itself while it waits in a join, or by a
            // thread already polling: polling there would wait on itself.
            if rayon::current_thread_index() == Some(owner) || BUSY.get() || done.load(Ordering::Acquire) {
                return;
            }
            BUSY.set(true);
            POLLING.fetch_add(1, Ordering::Relaxed);
            let mut idle = 0u32;
            while !done.load(Ordering::Acquire) {
                if matches!(rayon::yield_now(), Some(rayon::Yield::Executed)) {
                    idle = 0;
                } else if idle < SPIN_POLLS {
                    idle += 1;
                    std::hint::spin_loop();
                } else {
                    // A long serial stretch (or an oversubscribed machine):
                    // keep polling, but let the OS run other threads here.
                    std::thread::yield_now();
                }
            }
            POLLING.fetch_sub(1, Ordering::Relaxed);
            BUSY.set(false);
        });
    }
    op()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::time::{Duration, Instant};

    /// Waits up to 10 s for `POLLING == n`.
    fn polling_becomes(n: usize) -> bool {
        let t = Instant::now();
        while POLLING.load(Ordering::Relaxed) != n {
            if t.elapsed() > Duration::from_secs(10) {
                return false;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        true
    }

    #[test]
    fn busy_workers_poll_during_op_and_stop_after_it() {
        let pool = ThreadPool::new(2).unwrap();
        let sum = pool.install(|| {
            busy_workers(|| {
                // The other worker polls while this one is in serial code…
                assert!(polling_becomes(1), "no worker polled");
                // …runs parallel work, and nested calls just run.
                let s: u64 = (0..10_000u64).into_par_iter().map(|i| i * i).sum();
                s + busy_workers(|| (0..100u64).into_par_iter().sum::<u64>())
            })
        });
        assert_eq!(sum, (0..10_000u64).map(|i| i * i).sum::<u64>() + 4950);
        assert!(polling_becomes(0), "the poller did not stop");
        // A panic in `op` also releases the poller, and the pool still works.
        let r = pool.install(|| std::panic::catch_unwind(|| busy_workers(|| panic!("op failed"))));
        assert!(r.is_err());
        assert!(polling_becomes(0), "the poller did not stop after a panic");
        assert_eq!(pool.install(|| busy_workers(|| (1..=4u32).into_par_iter().product::<u32>())), 24);
        // One thread: no poller.
        let one = ThreadPool::new(1).unwrap();
        assert_eq!(one.install(|| busy_workers(|| POLLING.load(Ordering::Relaxed))), 0);
    }
}
