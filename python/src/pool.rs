//! Recycled batch buffers.
//!
//! A batch handed to Python becomes numpy arrays without a copy, and every fresh batch used to be
//! a fresh allocation: at 64 windows of 16 × 137 floats that is ~0.5 MiB written twice (zeroed,
//! then filled) into memory that is cold in every cache, which halved the throughput of the Rust
//! sampler's own benchmark (it reuses its buffers). Here the arrays borrow a buffer owned by a
//! small Python object, a [`Lease`], and when the last array or tensor viewing it is freed the
//! buffer goes back to the [`Pool`], where the prefetch workers take it again: same sizes, no
//! zeroing, warm pages. The pool keeps at most [`KEEP`] buffers of each size.

use std::cell::UnsafeCell;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

use numpy::ndarray::{ArrayViewD, IxDyn};
use numpy::{Element, PyArrayDyn};
use pyo3::prelude::*;

/// Buffers of one size kept for reuse, at most.
const KEEP: usize = 32;

/// Free buffers by element type and length.
#[derive(Default)]
pub struct Pool {
    f32s: Mutex<HashMap<usize, Vec<Vec<f32>>>>,
    u8s: Mutex<HashMap<usize, Vec<Vec<u8>>>>,
}

/// The element types a pool holds.
pub trait Pooled: Element + Copy + Default + Send + 'static {
    fn slot(pool: &Pool) -> &Mutex<HashMap<usize, Vec<Vec<Self>>>>;
    fn wrap(v: Vec<Self>) -> Buf;
}

impl Pooled for f32 {
    fn slot(pool: &Pool) -> &Mutex<HashMap<usize, Vec<Vec<f32>>>> {
        &pool.f32s
    }
    fn wrap(v: Vec<f32>) -> Buf {
        Buf::F32(v)
    }
}

impl Pooled for u8 {
    fn slot(pool: &Pool) -> &Mutex<HashMap<usize, Vec<Vec<u8>>>> {
        &pool.u8s
    }
    fn wrap(v: Vec<u8>) -> Buf {
        Buf::U8(v)
    }
}

impl Pool {
    /// A buffer of exactly `len` elements: a recycled one (contents stale) or a new one.
    pub fn take<T: Pooled>(&self, len: usize) -> Vec<T> {
        T::slot(self)
            .lock()
            .ok()
            .and_then(|mut m| m.get_mut(&len).and_then(|v| v.pop()))
            .unwrap_or_else(|| vec![T::default(); len])
    }

    /// Gives a buffer back for a later [`Pool::take`] of its length.
    pub fn put<T: Pooled>(&self, v: Vec<T>) {
        if let Ok(mut m) = T::slot(self).lock() {
            let list = m.entry(v.len()).or_default();
            if list.len() < KEEP {
                list.push(v);
            }
        }
    }
}

/// A buffer of one of the pooled types.
pub enum Buf {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

/// The Python object owning one buffer that numpy arrays borrow; gives it back on drop.
#[pyclass(module = "ptpdata._native", frozen)]
pub struct Lease {
    // Written by numpy (through the array's pointer) while Rust only holds it; read again only
    // in `drop`, when no array can see it any more.
    buf: Shared,
    pool: Weak<Pool>,
}

struct Shared(UnsafeCell<Option<Buf>>);
// SAFETY: the buffer is only touched by Rust at creation and in `drop` (exclusive by then); in
// between numpy reads and writes it under the GIL like any other array's memory.
unsafe impl Sync for Shared {}

impl Drop for Lease {
    fn drop(&mut self) {
        let (Some(buf), Some(pool)) = (self.buf.0.get_mut().take(), self.pool.upgrade()) else {
            return;
        };
        match buf {
            Buf::F32(v) => pool.put(v),
            Buf::U8(v) => pool.put(v),
        }
    }
}

/// `v` as a numpy array of `shape` that borrows it; `v` returns to `pool` once the array (and
/// every view of it, tensors made by `torch.from_numpy` included) is gone.
pub fn lend<'py, T: Pooled>(
    py: Python<'py>,
    pool: &Arc<Pool>,
    v: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let n: usize = shape.iter().product();
    if n != v.len() {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "internal: a buffer of {} elements for shape {shape:?}",
            v.len()
        )));
    }
    let lease = Bound::new(
        py,
        Lease {
            buf: Shared(UnsafeCell::new(Some(T::wrap(v)))),
            pool: Arc::downgrade(pool),
        },
    )?;
    // SAFETY: the buffer lives in the lease, which the array keeps alive as its base object, and
    // is neither moved nor reallocated before the lease is dropped.
    let ptr: *mut T = unsafe {
        match (*lease.get().buf.0.get()).as_mut() {
            Some(Buf::F32(v)) => v.as_mut_ptr() as *mut T,
            Some(Buf::U8(v)) => v.as_mut_ptr() as *mut T,
            None => unreachable!("set above"),
        }
    };
    let view: ArrayViewD<'_, T> = unsafe { ArrayViewD::from_shape_ptr(IxDyn(shape), ptr) };
    Ok(unsafe { PyArrayDyn::borrow_from_array(&view, lease.into_any()) })
}
