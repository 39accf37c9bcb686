//! Prefetch: worker threads assemble batches ahead of the consumer, through bounded queues.
//!
//! Batch `n` is defined by the [`Order`] alone (epoch after epoch), so the stream is the same
//! whatever the number of workers. Worker `w` of `W` fills batches `w, w + W, w + 2W, …` — it
//! computes each epoch's order itself, so no job queue or lock sits between the workers — and
//! sends them down its own bounded queue; the consumer takes batch `n` from queue `n % W`, which
//! restores the global order without reordering. Consumed batches can be handed back
//! ([`Prefetch::recycle`]) so that workers refill buffers instead of allocating them. At most
//! `depth` finished batches per worker are in flight, which bounds memory.

use std::sync::mpsc::{channel, sync_channel, Receiver, Sender};
use std::sync::Arc;
use std::thread::JoinHandle;

use crate::{Batch, Order, Sampler};

struct Worker {
    results: Receiver<(u64, Batch)>,
    free: Sender<Batch>,
}

/// An iterator of `(epoch, batch)` filled by worker threads; dropping it stops the workers.
pub struct Prefetch {
    workers: Vec<Worker>,
    next: u64,
    remaining: Option<u64>,
    threads: Vec<JoinHandle<()>>,
}

impl Prefetch {
    /// Starts `workers` threads (at least one) over `order`, for `epochs` epochs (`None`: endless),
    /// each keeping up to `depth` batches ready.
    pub fn start(
        sampler: Arc<Sampler>,
        order: Order,
        epochs: Option<u64>,
        workers: usize,
        depth: usize,
    ) -> Prefetch {
        let w_count = workers.max(1) as u64;
        let n_windows = sampler.len();
        let bs = order.batch_size.max(1);
        let per_epoch = order.epoch(n_windows, 0).len().div_ceil(bs) as u64;
        let remaining = epochs.map(|e| e * per_epoch);
        let mut handles = Vec::new();
        let mut ends = Vec::new();
        for w in 0..w_count {
            let (res_tx, res_rx) = sync_channel::<(u64, Batch)>(depth.max(1));
            let (free_tx, free_rx) = channel::<Batch>();
            let sampler = sampler.clone();
            handles.push(std::thread::spawn(move || {
                let mut n = 0u64; // global batch number
                for epoch in 0u64.. {
                    if epochs.is_some_and(|e| epoch >= e) || per_epoch == 0 {
                        return;
                    }
                    let ids = order.epoch(n_windows, epoch);
                    for chunk in ids.chunks(bs) {
                        if n % w_count == w {
                            let mut batch = free_rx.try_recv().unwrap_or_default();
                            sampler.fill_batch(chunk, &mut batch);
                            batch.origin = w as usize;
                            if res_tx.send((epoch, batch)).is_err() {
                                return;
                            }
                        }
                        n += 1;
                    }
                }
            }));
            ends.push(Worker {
                results: res_rx,
                free: free_tx,
            });
        }
        Prefetch {
            workers: ends,
            next: 0,
            remaining,
            threads: handles,
        }
    }

    /// Hands a consumed batch back so that a worker refills its buffers instead of allocating.
    pub fn recycle(&self, batch: Batch) {
        // Back to the worker that filled it: its buffers are still in that core's cache, and a
        // worker writing over lines another core holds would pay a cross-core transfer per line.
        if let Some(w) = self.workers.get(batch.origin) {
            let _ = w.free.send(batch);
        }
    }
}

impl Iterator for Prefetch {
    type Item = (u64, Batch);

    fn next(&mut self) -> Option<(u64, Batch)> {
        if self.remaining == Some(self.next) {
            return None;
        }
        let w = &self.workers[(self.next % self.workers.len() as u64) as usize];
        let item = w.results.recv().ok()?;
        self.next += 1;
        Some(item)
    }
}

impl Drop for Prefetch {
    fn drop(&mut self) {
        // Closing the result queues makes each worker's next send fail, and it returns.
        self.workers.clear();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
