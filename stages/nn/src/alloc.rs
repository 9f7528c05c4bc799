//! A global allocator that keeps large freed blocks for reuse: [`ReuseLarge`].
//!
//! A CPU forward pass allocates a fresh buffer for nearly every tensor op and frees it an op
//! later: pi3 at 518x224 moves buffers of 5-80 MB through the allocator thousands of times a
//! pass. glibc serves each one with `mmap` and returns it with `munmap` (above its 32 MB
//! threshold, and for every size on rayon's worker threads, whose arenas are 64 MB), so the
//! kernel zeroes every page of every tensor again on first touch: 10% of the samples of a
//! profiled pass were page faults and page clearing, and the faults serialise the two cores.
//! The same shapes recur layer after layer, so keeping freed blocks by size class and handing
//! them out again removes nearly all of it (`cargo bench -p ott3r-nn --bench kernels`).
//!
//! Blocks of at least [`LARGE`] bytes are mapped with `mmap` in size classes eight to an
//! octave (at most 12.5% rounding), kept on free at most [`CACHE_BYTES`] in all (the oldest
//! unmapped first) and handed out again to any request of the same class. Everything smaller
//! goes to the system allocator, whose own thresholds are fixed when the first block is mapped
//! (see `settle_system_heap`: left to adapt, glibc kept giving its heap back and faulting it in
//! again, since it no longer sees large blocks freed). [`disable`] before the first large
//! allocation sends every request to the system allocator, for baselines (`OTT3R_ALLOC=system`,
//! [`configure_from_env`]).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// Requests of this many bytes and more are served from mapped, reusable blocks.
pub const LARGE: usize = 1 << 20;
/// At most this many bytes of freed blocks are kept.
pub const CACHE_BYTES: usize = 2 << 30;
/// At most this many freed blocks are kept.
const SLOTS: usize = 256;
/// Mapped blocks are page aligned; a request for stricter alignment goes to the system.
const PAGE: usize = 4096;

/// The allocator; install it with `#[global_allocator] static A: ReuseLarge = ReuseLarge;`.
pub struct ReuseLarge;

static ENABLED: AtomicBool = AtomicBool::new(true);
static REUSED: AtomicUsize = AtomicUsize::new(0);
/// Fresh mappings so far; once it is not 0, turning reuse off would send mapped blocks to the
/// system allocator's `free`.
static MAPPED: AtomicUsize = AtomicUsize::new(0);

/// Send every request to the system allocator from now on (baselines). Refused (returns
/// false) once a large block has been mapped, whose `free` would then go to the wrong
/// allocator; there is no way back, since the system's large blocks must not come here.
pub fn disable() -> bool {
    if MAPPED.load(Ordering::SeqCst) > 0 {
        return false;
    }
    ENABLED.store(false, Ordering::SeqCst);
    true
}

/// Why `OTT3R_ALLOC` cannot be applied.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AllocError {
    /// A value other than `system` or `reuse`.
    #[error("OTT3R_ALLOC=`{0}`: expected `system` or `reuse`")]
    Unknown(String),
    /// The variable is set but not Unicode.
    #[error("OTT3R_ALLOC: {0}")]
    Unreadable(#[source] std::env::VarError),
    /// `system` asked for after a large block was mapped (see [`disable`]).
    #[error(
        "OTT3R_ALLOC=system: large blocks were already allocated; set it before the program starts"
    )]
    TooLate,
}

/// Applies `OTT3R_ALLOC` (`reuse`, the default, or `system`: every request to the system
/// allocator) and returns the choice's name; call it first thing in `main`, before anything
/// large is allocated. An unknown value is an error naming it.
pub fn configure_from_env() -> Result<&'static str, AllocError> {
    match choice(std::env::var("OTT3R_ALLOC"))? {
        "system" if !disable() => Err(AllocError::TooLate),
        name => Ok(name),
    }
}

/// `reuse` or `system` from the variable's value.
fn choice(var: Result<String, std::env::VarError>) -> Result<&'static str, AllocError> {
    match var.as_deref() {
        Err(std::env::VarError::NotPresent) | Ok("" | "reuse") => Ok("reuse"),
        Ok("system") => Ok("system"),
        Ok(other) => Err(AllocError::Unknown(other.to_string())),
        Err(e) => Err(AllocError::Unreadable(e.clone())),
    }
}

/// How many large requests were served from kept blocks and how many needed a fresh mapping.
pub fn counts() -> (usize, usize) {
    (
        REUSED.load(Ordering::Relaxed),
        MAPPED.load(Ordering::Relaxed),
    )
}

/// The bytes a request of `size >= LARGE` bytes is given: eight classes per power of two.
pub fn size_class(size: usize) -> usize {
    let octave = usize::BITS - 1 - size.leading_zeros();
    let step = 1usize << (octave - 3);
    size.div_ceil(step) * step
}

/// Freed blocks, newest last. A fixed array: the allocator must not allocate.
struct Kept {
    blocks: [(usize, usize); SLOTS],
    len: usize,
    bytes: usize,
}

static KEPT: Mutex<Kept> = Mutex::new(Kept {
    blocks: [(0, 0); SLOTS],
    len: 0,
    bytes: 0,
});

fn kept() -> std::sync::MutexGuard<'static, Kept> {
    // A panic while the lock is held cannot leave the array inconsistent (no code in it
    // panics), so a poisoned lock is still good.
    KEPT.lock().unwrap_or_else(|p| p.into_inner())
}

impl Kept {
    /// Take a kept block of `class` bytes, newest first (its pages are the likeliest cached).
    fn take(&mut self, class: usize) -> Option<*mut u8> {
        let i = (0..self.len).rev().find(|&i| self.blocks[i].0 == class)?;
        let (_, ptr) = self.blocks[i];
        self.blocks.copy_within(i + 1..self.len, i);
        self.len -= 1;
        self.bytes -= class;
        Some(ptr as *mut u8)
    }

    /// Keep a block, unmapping the oldest ones while the kept bytes or slots would overflow
    /// (rare: only when more than 2 GiB or 256 blocks are free at once). A block larger than
    /// the whole bound is unmapped at once.
    fn keep(&mut self, class: usize, ptr: *mut u8) {
        if class > CACHE_BYTES {
            return unsafe { unmap(ptr, class) };
        }
        while self.len == SLOTS || self.bytes + class > CACHE_BYTES {
            let (oldest, p) = self.blocks[0];
            unsafe { unmap(p as *mut u8, oldest) };
            self.bytes -= oldest;
            self.blocks.copy_within(1..self.len, 0);
            self.len -= 1;
        }
        self.blocks[self.len] = (class, ptr as usize);
        self.len += 1;
        self.bytes += class;
    }
}

unsafe fn map(bytes: usize) -> *mut u8 {
    let p = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            bytes,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
            -1,
            0,
        )
    };
    if p == libc::MAP_FAILED {
        return std::ptr::null_mut();
    }
    if MAPPED.fetch_add(1, Ordering::SeqCst) == 0 {
        settle_system_heap();
    }
    p as *mut u8
}

/// Free heap glibc keeps at the top of an arena before it gives pages back (`M_TRIM_THRESHOLD`).
pub const SYSTEM_TRIM: usize = 16 << 20;

/// Fixes glibc's thresholds for the requests it still serves (those below [`LARGE`]), once,
/// when the first large block is mapped.
///
/// glibc adapts its thresholds to what it sees freed: freeing a chunk it had mapped raises
/// its mmap threshold to that chunk's size and its trim threshold to twice that. Here it never
/// sees a large block, so both stay near their 128 KiB defaults, and glibc gave the top of its
/// heaps back to the kernel and took it again, faulting the pages in afresh, all through
/// training: the demo's tiny student (100 steps at 112x84) made 2809 `brk` calls and 245,000
/// page faults, against 838 and 90,000 with glibc alone. So: everything below [`LARGE`] from
/// the heaps (no mapping per request), and up to [`SYSTEM_TRIM`] of free heap kept; then the
/// same run made 413 `brk` calls and 40,000 page faults (64 MiB kept: no fewer).
fn settle_system_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        // SAFETY: mallopt only sets glibc's parameters (under its own lock); it allocates
        // nothing, so it cannot re-enter this allocator.
        libc::mallopt(libc::M_MMAP_THRESHOLD, LARGE as libc::c_int);
        libc::mallopt(libc::M_TRIM_THRESHOLD, SYSTEM_TRIM as libc::c_int);
    }
}

unsafe fn unmap(ptr: *mut u8, bytes: usize) {
    unsafe { libc::munmap(ptr as *mut libc::c_void, bytes) };
}

fn is_large(layout: &Layout) -> bool {
    layout.size() >= LARGE && layout.align() <= PAGE && ENABLED.load(Ordering::Relaxed)
}

impl ReuseLarge {
    /// A block of `layout`'s class, and whether it is fresh (zeroed by the kernel).
    unsafe fn large(&self, layout: &Layout) -> (*mut u8, bool) {
        let class = size_class(layout.size());
        if let Some(p) = kept().take(class) {
            REUSED.fetch_add(1, Ordering::Relaxed);
            return (p, false);
        }
        (unsafe { map(class) }, true)
    }
}

unsafe impl GlobalAlloc for ReuseLarge {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !is_large(&layout) {
            return unsafe { System.alloc(layout) };
        }
        unsafe { self.large(&layout).0 }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !is_large(&layout) {
            return unsafe { System.alloc_zeroed(layout) };
        }
        let (p, fresh) = unsafe { self.large(&layout) };
        if !fresh && !p.is_null() {
            unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if !is_large(&layout) {
            return unsafe { System.dealloc(ptr, layout) };
        }
        kept().keep(size_class(layout.size()), ptr);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        let (old_large, new_large) = (is_large(&layout), is_large(&new_layout));
        if !old_large && !new_large {
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        if old_large && new_large && size_class(layout.size()) == size_class(new_size) {
            return ptr;
        }
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            unsafe {
                std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_choice_is_reuse_by_default_and_unknown_values_are_named() {
        use std::env::VarError;
        assert_eq!(choice(Err(VarError::NotPresent)), Ok("reuse"));
        assert_eq!(choice(Ok(String::new())), Ok("reuse"));
        assert_eq!(choice(Ok("reuse".into())), Ok("reuse"));
        assert_eq!(choice(Ok("system".into())), Ok("system"));
        let e = choice(Ok("jemalloc".into())).unwrap_err().to_string();
        assert!(e.contains("`jemalloc`") && e.contains("system"), "{e}");
    }

    #[test]
    fn size_classes_round_up_by_at_most_an_eighth() {
        for size in [LARGE, LARGE + 1, 3 * LARGE / 2 + 7, 78 << 20, (1 << 31) - 1] {
            let c = size_class(size);
            assert!(c >= size && (c - size) * 8 <= size, "{size} -> {c}");
            assert_eq!(c % PAGE, 0);
            assert_eq!(size_class(c), c, "a class is its own class");
        }
        assert_eq!(size_class(LARGE), LARGE);
    }

    /// The allocator used directly (not installed): blocks are reused by class, keep their
    /// contents through realloc, and zeroed requests come back zeroed even when reused.
    #[test]
    fn large_blocks_are_reused_and_zeroed_on_request() {
        let a = ReuseLarge;
        let layout = Layout::from_size_align(5 << 20, 64).unwrap();
        unsafe {
            let p = a.alloc(layout);
            assert!(!p.is_null());
            p.write_bytes(7, layout.size());
            a.dealloc(p, layout);
            // Another size of the same class gets a kept block (this test's or a parallel
            // test's: the cache is process-wide), zeroed on request.
            let same_class = Layout::from_size_align((5 << 20) - 4095, 64).unwrap();
            let (reused0, _) = counts();
            let q = a.alloc_zeroed(same_class);
            assert!(!q.is_null());
            assert!(counts().0 > reused0, "a block of the same class was kept");
            assert!(std::slice::from_raw_parts(q, same_class.size())
                .iter()
                .all(|&b| b == 0));
            q.write_bytes(9, same_class.size());
            // Growing keeps the contents.
            let r = a.realloc(q, same_class, 9 << 20);
            let grown = Layout::from_size_align(9 << 20, 64).unwrap();
            assert!(std::slice::from_raw_parts(r, same_class.size())
                .iter()
                .all(|&b| b == 9));
            // Shrinking below LARGE moves it to the system allocator, contents kept.
            let s = a.realloc(r, grown, 1000);
            assert!(std::slice::from_raw_parts(s, 1000).iter().all(|&b| b == 9));
            a.dealloc(s, Layout::from_size_align(1000, 64).unwrap());
            // Small requests and over-aligned ones are the system's.
            let small = Layout::from_size_align(100, 8).unwrap();
            let t = a.alloc(small);
            a.dealloc(t, small);
            let aligned = Layout::from_size_align(2 << 20, 1 << 16).unwrap();
            let u = a.alloc(aligned);
            assert_eq!(u as usize % (1 << 16), 0);
            a.dealloc(u, aligned);
        }
    }

    #[test]
    fn the_kept_bytes_stay_bounded() {
        let mut k = Kept {
            blocks: [(0, 0); SLOTS],
            len: 0,
            bytes: 0,
        };
        let class = 1 << 30;
        unsafe {
            for _ in 0..3 {
                let p = map(class);
                assert!(!p.is_null());
                k.keep(class, p);
                assert!(k.bytes <= CACHE_BYTES);
            }
            assert_eq!(
                k.len, 2,
                "two 1 GiB blocks fit the 2 GiB bound, the oldest went"
            );
            while let Some(p) = k.take(class) {
                unmap(p, class);
            }
        }
        assert_eq!((k.len, k.bytes), (0, 0));
    }
}
