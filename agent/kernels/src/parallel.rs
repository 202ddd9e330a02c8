//! Long loops on libtorch's OpenMP threads: libgomp's `GOMP_parallel`, looked up in the process
//! (present once libtorch is loaded), with libtorch's thread count (`omp_get_max_threads` of the
//! calling thread, which `tch::set_num_threads` sets). Threads of our own would compete with
//! libtorch's workers, which spin between operations (measured slower on 2 cores). Without
//! libgomp in the process every loop runs on the calling thread.
//!
//! A panic in a part is caught on its thread (it must not unwind through OpenMP's C frames) and
//! raised again on the calling thread once every part has returned.

use std::any::Any;
use std::ffi::{c_int, c_uint, c_void};
use std::ops::Range;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::Mutex;

/// Loops shorter than this run on the calling thread alone (libtorch's grain size).
pub(crate) const PARALLEL_MIN: usize = 32_768;

type ParallelFn = unsafe extern "C" fn(extern "C" fn(*mut c_void), *mut c_void, c_uint, c_uint);
type IntFn = unsafe extern "C" fn() -> c_int;

/// libgomp's entry points.
struct OpenMp {
    parallel: ParallelFn,
    thread_num: IntFn,
    num_threads: IntFn,
    max_threads: IntFn,
}

fn openmp() -> Option<&'static OpenMp> {
    static RUNTIME: std::sync::OnceLock<Option<OpenMp>> = std::sync::OnceLock::new();
    RUNTIME
        .get_or_init(|| {
            let find = |name: &std::ffi::CStr| {
                // SAFETY: dlsym only looks a name up in the symbols already loaded.
                let symbol = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
                (!symbol.is_null()).then_some(symbol)
            };
            let parallel = find(c"GOMP_parallel")?;
            let thread_num = find(c"omp_get_thread_num")?;
            let num_threads = find(c"omp_get_num_threads")?;
            let max_threads = find(c"omp_get_max_threads")?;
            // SAFETY: each symbol is libgomp's function of that name, whose C signature is the
            // type it is cast to (libgomp's ABI).
            Some(unsafe {
                OpenMp {
                    parallel: std::mem::transmute::<*mut c_void, ParallelFn>(parallel),
                    thread_num: std::mem::transmute::<*mut c_void, IntFn>(thread_num),
                    num_threads: std::mem::transmute::<*mut c_void, IntFn>(num_threads),
                    max_threads: std::mem::transmute::<*mut c_void, IntFn>(max_threads),
                }
            })
        })
        .as_ref()
}

/// One parallel loop: its length and body, shared by the OpenMP threads.
struct Loop<'a> {
    len: usize,
    /// Parts start at multiples of this.
    align: usize,
    body: &'a (dyn Fn(Range<usize>) + Sync),
    openmp: &'static OpenMp,
    /// The first panic of a part, raised again on the calling thread.
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

/// Each OpenMP thread's part of a [`Loop`]: equal ranges, multiples of `align` items.
extern "C" fn run_part(data: *mut c_void) {
    // SAFETY: `data` is the `Loop` that `parallel_parts` keeps alive until every thread returns.
    let job = unsafe { &*(data as *const Loop) };
    // SAFETY: called inside the parallel region, as OpenMP allows.
    let thread = unsafe { (job.openmp.thread_num)() } as usize;
    // SAFETY: as above.
    let threads = (unsafe { (job.openmp.num_threads)() } as usize).max(1);
    let part = job.len.div_ceil(threads).next_multiple_of(job.align);
    let start = (thread * part).min(job.len);
    let end = (start + part).min(job.len);
    if start < end {
        if let Err(payload) = catch_unwind(AssertUnwindSafe(|| (job.body)(start..end))) {
            let mut first = job.panic.lock().unwrap_or_else(|e| e.into_inner());
            first.get_or_insert(payload);
        }
    }
}

/// Runs `body` over `0..len` in disjoint parts starting at multiples of `align`, on libtorch's
/// OpenMP threads (the calling thread among them) when `worth_it`, else on the calling thread.
/// A part's panic is raised again here.
pub(crate) fn parallel_parts(
    len: usize,
    align: usize,
    worth_it: bool,
    body: &(dyn Fn(Range<usize>) + Sync),
) {
    let Some(openmp) = openmp().filter(|_| worth_it) else {
        return body(0..len);
    };
    // SAFETY: a plain query of the calling thread's OpenMP settings.
    let threads = unsafe { (openmp.max_threads)() }.max(1) as c_uint;
    if threads == 1 {
        return body(0..len);
    }
    let job = Loop { len, align, body, openmp, panic: Mutex::new(None) };
    // SAFETY: GOMP_parallel runs run_part on `threads` threads and returns when all have
    // finished, so `job` outlives every use; run_part lets no panic unwind into it.
    unsafe { (openmp.parallel)(run_part, &job as *const Loop as *mut c_void, threads, 0) };
    if let Some(payload) = job.panic.into_inner().unwrap_or_else(|e| e.into_inner()) {
        resume_unwind(payload);
    }
}

/// Runs `body` over `0..len` in disjoint parts (aligned to 16 items) when the loop is long.
pub(crate) fn parallel_for(len: usize, body: &(dyn Fn(Range<usize>) + Sync)) {
    parallel_parts(len, 16, len >= PARALLEL_MIN, body);
}

/// A mutable slice that the parts of one parallel loop write disjoint ranges of.
pub(crate) struct Shared<'a, T> {
    start: *mut T,
    len: usize,
    _slice: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: parts only touch disjoint ranges (the `part` contract), and T itself may be sent.
unsafe impl<T: Send> Sync for Shared<'_, T> {}

impl<'a, T> Shared<'a, T> {
    pub(crate) fn new(slice: &'a mut [T]) -> Self {
        Self { start: slice.as_mut_ptr(), len: slice.len(), _slice: std::marker::PhantomData }
    }

    /// The elements `range` of the slice.
    ///
    /// # Safety
    /// Ranges used at the same time must be disjoint.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn part(&self, range: Range<usize>) -> &mut [T] {
        assert!(
            range.start <= range.end && range.end <= self.len,
            "part {range:?} of {}",
            self.len
        );
        // SAFETY: in bounds (checked) of the slice `new` borrowed for 'a, disjoint from other
        // live parts (the caller's contract).
        unsafe { std::slice::from_raw_parts_mut(self.start.add(range.start), range.len()) }
    }
}

/// Runs `body(range, ys[range])` over disjoint parts of `ys` (aligned to 16) when it is long.
pub(crate) fn for_parts<T: Send>(ys: &mut [T], body: &(dyn Fn(Range<usize>, &mut [T]) + Sync)) {
    let len = ys.len();
    let ys = Shared::new(ys);
    // SAFETY: the parts' ranges are disjoint.
    parallel_for(len, &|r| body(r.clone(), unsafe { ys.part(r) }));
}

/// The body of a [`for_parts3`] loop: a range and the three slices' parts of it.
pub(crate) type Body3<'a, A, B, C> =
    &'a (dyn Fn(Range<usize>, &mut [A], &mut [B], &mut [C]) + Sync);

/// Runs `body(range, a[range], b[range], c[range])` over disjoint parts of three equally long
/// slices when they are long.
pub(crate) fn for_parts3<A: Send, B: Send, C: Send>(
    a: &mut [A],
    b: &mut [B],
    c: &mut [C],
    body: Body3<A, B, C>,
) {
    let len = a.len();
    assert!(b.len() == len && c.len() == len, "slices of unequal length");
    let (a, b, c) = (Shared::new(a), Shared::new(b), Shared::new(c));
    parallel_for(len, &|r| {
        // SAFETY: the parts' ranges are disjoint.
        let pa = unsafe { a.part(r.clone()) };
        // SAFETY: as above.
        let pb = unsafe { b.part(r.clone()) };
        // SAFETY: as above.
        let pc = unsafe { c.part(r.clone()) };
        body(r, pa, pb, pc)
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_cover_the_range_once_and_a_part_panic_reaches_the_caller() {
        let mut ys = vec![0u32; 100_000];
        for_parts(&mut ys, &|r, part| {
            for (y, i) in part.iter_mut().zip(r) {
                *y += i as u32;
            }
        });
        assert!(ys.iter().enumerate().all(|(i, &y)| y == i as u32));
        let caught = catch_unwind(|| {
            parallel_parts(100_000, 16, true, &|r| assert!(r.start > 0, "a part panicked"))
        });
        assert!(caught.is_err());
    }
}
