//! Filling items on worker threads ahead of the consumer, in order.
//!
//! The same scheme as the sampler's `Prefetch`, over any list of jobs: worker `w` of `W` fills
//! jobs `w, w + W, …` and sends them down its own bounded queue; the consumer takes job `n` from
//! queue `n % W`, which keeps the order without a reorder buffer. At most `depth` finished items
//! per worker are in flight, which bounds memory. Dropping the prefetcher stops the workers.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

pub struct Prefetcher<T> {
    queues: Vec<Receiver<T>>,
    next: usize,
    jobs: usize,
    threads: Vec<JoinHandle<()>>,
}

impl<T: Send + 'static> Prefetcher<T> {
    /// Starts `workers` threads computing `fill(k)` for `k in 0..jobs`.
    pub fn start(
        jobs: usize,
        workers: usize,
        depth: usize,
        fill: Arc<dyn Fn(usize) -> T + Send + Sync>,
    ) -> Self {
        let w_count = workers.clamp(1, jobs.max(1));
        let mut queues = Vec::with_capacity(w_count);
        let mut threads = Vec::with_capacity(w_count);
        for w in 0..w_count {
            let (tx, rx) = sync_channel::<T>(depth.max(1));
            let fill = fill.clone();
            let spawned = std::thread::Builder::new()
                .name(format!("ptpdata-fill-{w}"))
                .spawn(move || {
                    for k in (w..jobs).step_by(w_count) {
                        if tx.send(fill(k)).is_err() {
                            return;
                        }
                    }
                });
            // a thread that cannot be started leaves its queue closed: the consumer's `recv`
            // fails and the iteration ends early instead of hanging
            if let Ok(t) = spawned {
                threads.push(t);
            }
            queues.push(rx);
        }
        Prefetcher {
            queues,
            next: 0,
            jobs,
            threads,
        }
    }

    /// Jobs not yet taken.
    pub fn remaining(&self) -> usize {
        self.jobs - self.next
    }

    /// The next item in job order (blocking), `None` after the last.
    pub fn next_item(&mut self) -> Option<T> {
        if self.next >= self.jobs {
            return None;
        }
        let item = self.queues[self.next % self.queues.len()].recv().ok()?;
        self.next += 1;
        Some(item)
    }
}

impl<T> Drop for Prefetcher<T> {
    fn drop(&mut self) {
        // Closing the queues makes each worker's next send fail, and it returns.
        self.queues.clear();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
