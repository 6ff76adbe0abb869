//! Seeded mutation fuzzing for the readers' tests (MCAP, CDR, msgpack frames, safetensors headers, config
//! JSON): every test suite runs the same few thousand mutants of its seed files in seconds, and fails on a
//! panic or on a single allocation larger than a bound proportional to the input — the two ways a reader
//! of untrusted bytes takes a process down. Longer, coverage-guided runs are the `cargo fuzz` targets in
//! `fuzz/`.
//!
//! The allocation bound needs [`CountingAllocator`] as the test binary's global allocator:
//! ```ignore
//! #[global_allocator]
//! static ALLOC: maq::fuzzing::CountingAllocator = maq::fuzzing::CountingAllocator;
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

thread_local! {
    /// The largest single allocation (or reallocation target) of this thread since the last reset.
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

/// The system allocator, remembering per thread the largest single allocation.
pub struct CountingAllocator;

fn note(size: usize) {
    // `try_with`: allocations during thread teardown, after the slot is gone, are not counted.
    let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds `GlobalAlloc`'s contract; the
// bookkeeping touches only a const-initialized thread-local `Cell`, which neither allocates nor unwinds.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Runs `f` and returns its result with the largest single allocation it made on this thread (0 unless
/// [`CountingAllocator`] is the global allocator).
pub fn largest_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let before = LARGEST.with(|l| l.replace(0));
    let out = f();
    let largest = LARGEST.with(|l| l.replace(before.max(l.get())));
    (out, largest)
}

/// Values that length and count fields are worth overwriting with: zero, one, just past the input, and the
/// extremes of each width.
fn interesting(len: usize) -> [u64; 12] {
    let l = len as u64;
    [0, 1, l, l + 1, l.saturating_mul(2), 0x7f, 0xff, 0xffff, 0x7fff_ffff, 0xffff_fff0, 1 << 40, u64::MAX]
}

/// Mutates byte strings the ways corrupt and hostile files differ from good ones.
pub struct Mutator {
    rng: StdRng,
}

impl Mutator {
    pub fn new(seed: u64) -> Self {
        Self { rng: StdRng::seed_from_u64(seed) }
    }

    /// One to three stacked mutations of `input`; `others` are spliced in from.
    pub fn mutate(&mut self, input: &[u8], others: &[Vec<u8>]) -> Vec<u8> {
        let mut out = input.to_vec();
        for _ in 0..self.rng.random_range(1..=3) {
            self.mutate_once(&mut out, others);
        }
        out
    }

    fn mutate_once(&mut self, out: &mut Vec<u8>, others: &[Vec<u8>]) {
        if out.is_empty() {
            out.push(self.rng.random());
            return;
        }
        let at = self.rng.random_range(0..out.len());
        match self.rng.random_range(0..6) {
            // Bit flips.
            0 => {
                for _ in 0..self.rng.random_range(1..=8) {
                    let i = self.rng.random_range(0..out.len());
                    out[i] ^= 1 << self.rng.random_range(0..8);
                }
            }
            // Truncation.
            1 => out.truncate(at),
            // A length-like field overwritten, either byte order.
            2 => {
                let width = [1usize, 2, 4, 8][self.rng.random_range(0..4)];
                let values = interesting(out.len());
                let v = values[self.rng.random_range(0..values.len())];
                let bytes = if self.rng.random() { v.to_le_bytes() } else { v.to_be_bytes() };
                let field = if self.rng.random() { &bytes[..width] } else { &bytes[8 - width..] };
                for (i, b) in field.iter().enumerate() {
                    if let Some(slot) = out.get_mut(at + i) {
                        *slot = *b;
                    }
                }
            }
            // A splice: this input's head, another's tail.
            3 => {
                let other = if others.is_empty() { out.clone() } else { others[self.rng.random_range(0..others.len())].clone() };
                let from = self.rng.random_range(0..=other.len());
                out.truncate(at);
                out.extend_from_slice(&other[from..]);
            }
            // A range duplicated in place (records or values repeated).
            4 => {
                let end = self.rng.random_range(at..=out.len().min(at + 64));
                let copy = out[at..end].to_vec();
                out.splice(at..at, copy);
            }
            // A range removed.
            _ => {
                let end = self.rng.random_range(at..=out.len().min(at + 64));
                out.drain(at..end);
            }
        }
    }
}

/// What a fuzz run did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FuzzReport {
    pub cases: usize,
    /// Mutants the reader accepted (the rest it rejected with an error).
    pub accepted: usize,
    /// The largest single allocation of any case, in bytes.
    pub largest_allocation: usize,
    pub elapsed: Duration,
}

/// Runs `read` on every seed and on `cases` mutants of them (from `seed`), and panics, naming the case, if
/// `read` panics or makes a single allocation larger than `bound(input length)`. `read` returns whether it
/// accepted the input. Needs [`CountingAllocator`] as the global allocator.
pub fn fuzz(seeds: &[Vec<u8>], cases: usize, seed: u64, bound: impl Fn(usize) -> usize, mut read: impl FnMut(&[u8]) -> bool) -> FuzzReport {
    let ((), probe) = largest_allocation(|| drop(std::hint::black_box(vec![0u8; 1 << 20])));
    assert!(probe >= 1 << 20, "fuzz: install maq::fuzzing::CountingAllocator as the test binary's global allocator");
    assert!(!seeds.is_empty(), "fuzz: no seeds");
    let started = Instant::now();
    let mut mutator = Mutator::new(seed);
    let mut report = FuzzReport::default();
    for case in 0..seeds.len() + cases {
        let input = match seeds.get(case) {
            Some(s) => s.clone(),
            None => mutator.mutate(&seeds[case % seeds.len()], seeds),
        };
        let (outcome, largest) = largest_allocation(|| catch_unwind(AssertUnwindSafe(|| read(&input))));
        let accepted =
            outcome.unwrap_or_else(|_| panic!("fuzz case {case} (seed {seed}, {} bytes) panicked: {:02x?}", input.len(), head(&input)));
        let limit = bound(input.len());
        assert!(
            largest <= limit,
            "fuzz case {case} (seed {seed}): one allocation of {largest} bytes for {} input bytes (bound {limit})",
            input.len()
        );
        report.cases += 1;
        report.accepted += accepted as usize;
        report.largest_allocation = report.largest_allocation.max(largest);
    }
    report.elapsed = started.elapsed();
    report
}

/// The start of an input, for naming a failing case.
fn head(input: &[u8]) -> &[u8] {
    &input[..input.len().min(64)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static ALLOC: CountingAllocator = CountingAllocator;

    #[test]
    fn fuzz_runs_every_case_and_fails_on_panics_and_large_allocations() {
        let seeds = vec![b"abcdef".to_vec(), b"ghijklmnop".to_vec()];
        let report = fuzz(&seeds, 100, 1, |n| 64 * n + 4096, |b| b.len() > 3);
        assert_eq!(report.cases, 102);
        assert!(report.accepted > 0 && report.accepted < 102, "{report:?}");
        let large = catch_unwind(|| fuzz(&seeds, 10, 1, |n| n + 4096, |b| std::hint::black_box(vec![0u8; b.len() << 20]).len() > 1));
        let message = large.unwrap_err().downcast::<String>().unwrap();
        assert!(message.contains("one allocation of"), "{message}");
        let panics = catch_unwind(|| fuzz(&seeds, 10, 1, |n| n + 4096, |b| b[100] > 0));
        assert!(panics.unwrap_err().downcast::<String>().unwrap().contains("fuzz case 0"));
        let ((), largest) = largest_allocation(|| drop(std::hint::black_box(Vec::<u64>::with_capacity(1000))));
        assert_eq!(largest, 8000);
    }

    #[test]
    fn mutants_are_reproducible_and_varied() {
        let seed = b"\x89MCAP0\r\n some records of a file".to_vec();
        let run = |s| (0..200).map(|_| Mutator::new(s).mutate(&seed, &[])).collect::<Vec<_>>();
        assert_eq!(run(3), run(3));
        let mut m = Mutator::new(4);
        let mutants: Vec<Vec<u8>> = (0..500).map(|_| m.mutate(&seed, std::slice::from_ref(&seed))).collect();
        assert!(mutants.iter().any(|x| x.len() < seed.len()) && mutants.iter().any(|x| x.len() > seed.len()));
        let distinct: std::collections::BTreeSet<&Vec<u8>> = mutants.iter().collect();
        assert!(distinct.len() > 400, "{} distinct mutants of 500", distinct.len());
        assert!(mutants.iter().any(|x| x.windows(4).any(|w| w == [0xff, 0xff, 0xff, 0xf0] || w == [0xf0, 0xff, 0xff, 0xff])));
    }
}
