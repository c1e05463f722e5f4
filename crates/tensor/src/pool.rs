//! The engine's rayon pool.

use std::sync::OnceLock;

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
