//! What watches every fuzz case: the test binary's global allocator (the
//! largest single request; requests over [`ALLOC_LIMIT`] are refused and
//! reported, naming the case, before the process can die of them), the
//! largest single allocation SQLite made (it has its own allocator), and a
//! watchdog thread that aborts the process, naming the case, when one case
//! runs longer than [`CASE_TIME_LIMIT`].

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::Write as _;
use std::mem::ManuallyDrop;
use std::os::fd::FromRawFd as _;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Largest single allocation a case may request (1 GiB).
pub const ALLOC_LIMIT: usize = 1 << 30;
/// Longest a case (all its entry points) may run.
pub const CASE_TIME_LIMIT: Duration = Duration::from_secs(10);

/// What a worker thread is doing, for the allocator's and the watchdog's
/// messages: plain `Copy` data, so the allocator can read it without
/// allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tag {
    pub case: u64,
    pub seed_bag: &'static str,
    pub kind: &'static str,
    pub seed: u64,
    /// The mutation's offset in the storage file (or line in metadata.yaml).
    pub offset: u64,
    pub entry: &'static str,
}

impl Tag {
    pub const IDLE: Tag = Tag {
        case: u64::MAX,
        seed_bag: "-",
        kind: "-",
        seed: 0,
        offset: 0,
        entry: "-",
    };
}

thread_local! {
    static CURRENT: Cell<Tag> = const { Cell::new(Tag::IDLE) };
}

/// Sets what this thread is running (allocator messages name it).
pub fn set_current(tag: Tag) {
    CURRENT.with(|c| c.set(tag));
}

static LARGEST: AtomicUsize = AtomicUsize::new(0);
static REFUSED: AtomicUsize = AtomicUsize::new(0);
static REFUSED_LARGEST: AtomicUsize = AtomicUsize::new(0);

/// The system allocator, watching the size of each request.
pub struct TrackingAllocator;

/// Writes `parts` to stderr with one `write` per part: no allocation (it
/// runs inside the allocator).
fn raw_stderr(parts: &[&[u8]]) {
    // SAFETY: fd 2 is open for the whole test; ManuallyDrop keeps it open.
    let mut f = ManuallyDrop::new(unsafe { std::fs::File::from_raw_fd(2) });
    for p in parts {
        let _ = f.write_all(p);
    }
}

/// Decimal digits of `v` in `buf` (no allocation).
fn digits(mut v: u64, buf: &mut [u8; 20]) -> &[u8] {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            return &buf[i..];
        }
    }
}

/// Records a request of `size` bytes; false (refuse it) when over the limit.
fn admit(size: usize) -> bool {
    LARGEST.fetch_max(size, Ordering::Relaxed);
    if size <= ALLOC_LIMIT {
        return true;
    }
    REFUSED.fetch_add(1, Ordering::Relaxed);
    REFUSED_LARGEST.fetch_max(size, Ordering::Relaxed);
    let t = CURRENT.with(Cell::get);
    let (mut a, mut b, mut c, mut d) = ([0u8; 20], [0u8; 20], [0u8; 20], [0u8; 20]);
    raw_stderr(&[
        b"bag fuzz: REFUSED an allocation of ",
        digits(size as u64, &mut a),
        b" bytes (> 1 GiB) in case ",
        digits(t.case, &mut b),
        b" (seed bag ",
        t.seed_bag.as_bytes(),
        b", kind ",
        t.kind.as_bytes(),
        b", seed ",
        digits(t.seed, &mut c),
        b", offset ",
        digits(t.offset, &mut d),
        b", entry point ",
        t.entry.as_bytes(),
        b"); an infallible allocation aborts the process now\n",
    ]);
    false
}

// SAFETY: every call is forwarded to `System` unchanged, or refused with a
// null pointer, which the `GlobalAlloc` contract allows.
unsafe impl GlobalAlloc for TrackingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if admit(layout.size()) {
            unsafe { System.alloc(layout) }
        } else {
            std::ptr::null_mut()
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if admit(layout.size()) {
            unsafe { System.alloc_zeroed(layout) }
        } else {
            std::ptr::null_mut()
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if admit(new_size) {
            unsafe { System.realloc(ptr, layout, new_size) }
        } else {
            std::ptr::null_mut()
        }
    }
}

/// (largest request, requests refused, largest refused) so far.
pub fn allocations() -> (usize, usize, usize) {
    (
        LARGEST.load(Ordering::Relaxed),
        REFUSED.load(Ordering::Relaxed),
        REFUSED_LARGEST.load(Ordering::Relaxed),
    )
}

/// The largest single allocation SQLite's own allocator was asked for
/// (`SQLITE_STATUS_MALLOC_SIZE`; SQLite does not use the Rust allocator).
pub fn sqlite_largest_malloc() -> i64 {
    let (mut current, mut highwater) = (0i64, 0i64);
    // SAFETY: plain out-parameters; SQLite's status counters are thread-safe.
    let rc = unsafe {
        rusqlite::ffi::sqlite3_status64(
            rusqlite::ffi::SQLITE_STATUS_MALLOC_SIZE,
            &mut current,
            &mut highwater,
            0,
        )
    };
    assert_eq!(rc, rusqlite::ffi::SQLITE_OK, "sqlite3_status64");
    highwater
}

/// Per worker: when its current case started, and which it is.
type Slots = Arc<Mutex<Vec<Option<(Instant, Tag)>>>>;

/// Aborts the process, naming the case, when a worker's case runs longer
/// than [`CASE_TIME_LIMIT`].
pub struct Watchdog {
    slots: Slots,
    done: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Watchdog {
    pub fn start(workers: usize) -> Watchdog {
        let slots: Slots = Arc::new(Mutex::new(vec![None; workers]));
        let done = Arc::new(AtomicBool::new(false));
        let thread = {
            let (slots, done) = (Arc::clone(&slots), Arc::clone(&done));
            std::thread::spawn(move || {
                while !done.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(100));
                    let slots = slots.lock().unwrap_or_else(|e| e.into_inner());
                    for (worker, slot) in slots.iter().enumerate() {
                        if let Some((start, tag)) = slot {
                            if start.elapsed() > CASE_TIME_LIMIT {
                                eprintln!(
                                    "bag fuzz: HANG: worker {worker} has been running case {tag:?} for {:?} (> {CASE_TIME_LIMIT:?}); aborting",
                                    start.elapsed()
                                );
                                std::process::abort();
                            }
                        }
                    }
                }
            })
        };
        Watchdog {
            slots,
            done,
            thread: Some(thread),
        }
    }

    /// Worker `worker` starts (`Some`) or finished (`None`) a case.
    pub fn set(&self, worker: usize, tag: Option<Tag>) {
        let mut slots = self.slots.lock().unwrap_or_else(|e| e.into_inner());
        slots[worker] = tag.map(|t| (Instant::now(), t));
    }

    /// The entry point of worker `worker`'s running case changed.
    pub fn entry(&self, worker: usize, entry: &'static str) {
        let mut slots = self.slots.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, tag)) = slots[worker].as_mut() {
            tag.entry = entry;
        }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
