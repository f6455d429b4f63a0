//! Fuzzing on the stable toolchain: the shared pieces of the workspace's
//! `fuzz` tests (`bus/tests/fuzz.rs`, `runlog/tests/fuzz.rs`,
//! `recorder/tests/fuzz.rs`, `learner/tests/fuzz_experiment.rs`).
//!
//! * [`config`]: the proptest configuration, [`DEFAULT_CASES`] cases per
//!   target unless `PILCO_FUZZ_CASES` says otherwise (CI runs the default
//!   with `PROPTEST_RNG_SEED=20261213`; a local campaign sets, say,
//!   `PILCO_FUZZ_CASES=100000`).
//! * [`corpus`]: the committed inputs of a target
//!   (`<crate>/tests/fuzz-corpus/<target>/`), replayed before the random
//!   cases: interesting inputs and every crasher once fixed.
//! * [`mutated`]: structure-aware mutations of valid inputs (bit flips,
//!   byte overwrites, truncations, insertions, deletions, splices of two
//!   inputs, and huge little-endian `u32`/`u64` length prefixes, the
//!   classic allocation bomb of length-prefixed formats);
//!   [`mutated_text`] adds the textual mutations of a configuration file
//!   (numbers replaced by huge, negative, non-finite or malformed ones,
//!   lines dropped or duplicated).
//! * [`CappedAlloc`]: a global allocator for fuzz test binaries that
//!   refuses any single allocation above a cap and any growth of the live
//!   heap above another, so an allocation bomb fails the test (the process
//!   aborts with "memory allocation of N bytes failed") instead of going
//!   unnoticed or swapping the machine.

use proptest::prelude::*;
use proptest::test_runner::Config;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Cases per fuzz target when `PILCO_FUZZ_CASES` is not set.
pub const DEFAULT_CASES: u32 = 256;

/// The environment variable that sets the cases per target.
pub const CASES_VAR: &str = "PILCO_FUZZ_CASES";

/// Cases per target: `PILCO_FUZZ_CASES` or [`DEFAULT_CASES`].
///
/// # Panics
/// If `PILCO_FUZZ_CASES` is set but not a positive integer (a test helper:
/// the test fails with the reason).
pub fn cases() -> u32 {
    match std::env::var(CASES_VAR) {
        Ok(v) => match v.trim().parse::<u32>() {
            Ok(n) if n > 0 => n,
            _ => panic!("{CASES_VAR} = {v:?}: expected a positive integer"),
        },
        Err(_) => DEFAULT_CASES,
    }
}

/// The proptest configuration of a fuzz target: [`cases`] cases, no
/// regression files (the corpus plays that part), little shrinking time.
pub fn config() -> Config {
    Config {
        cases: cases(),
        failure_persistence: None,
        max_shrink_iters: 2048,
        ..Config::default()
    }
}

/// The corpus directory of `target` in the crate at `manifest_dir`
/// (`env!("CARGO_MANIFEST_DIR")`): `tests/fuzz-corpus/<target>`.
pub fn corpus_dir(manifest_dir: &str, target: &str) -> PathBuf {
    Path::new(manifest_dir)
        .join("tests")
        .join("fuzz-corpus")
        .join(target)
}

/// Every file of the corpus of `target`, sorted by name, as (name, bytes).
///
/// # Panics
/// If the directory is missing, empty or unreadable: a target's corpus is
/// committed, and a fuzz test that replays nothing must not pass.
pub fn corpus(manifest_dir: &str, target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = corpus_dir(manifest_dir, target);
    let entries =
        std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("corpus {}: {e}", dir.display()));
    let mut files: Vec<(String, Vec<u8>)> = entries
        .map(|entry| {
            let path = entry
                .unwrap_or_else(|e| panic!("corpus {}: {e}", dir.display()))
                .path();
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            (name, bytes)
        })
        .collect();
    files.sort();
    assert!(!files.is_empty(), "corpus {} is empty", dir.display());
    files
}

/// A position in something of a size only known when a mutation is
/// applied: the fraction `self.0 / 2^64` of the size (as proptest's
/// `sample::Pick`, which cannot be built by hand).
#[derive(Debug, Clone, Copy)]
pub struct Pick(pub u64);

impl Pick {
    /// The position in a collection of `size > 0` elements.
    pub fn index(&self, size: usize) -> usize {
        ((size as u128 * u128::from(self.0)) >> 64) as usize
    }
}

fn pick() -> impl Strategy<Value = Pick> {
    any::<u64>().prop_map(Pick)
}

/// Length-prefix values that make a naive decoder allocate without bound.
pub const HUGE_LENGTHS: [u64; 7] = [
    u64::MAX,
    i64::MAX as u64,
    1 << 40,
    1 << 32,
    u32::MAX as u64,
    1 << 28,
    1 << 20,
];

/// One mutation of a byte string.
#[derive(Debug, Clone)]
pub enum Mutation {
    /// Flip bit `bit` of the byte at an index.
    FlipBit(Pick, u8),
    /// Overwrite the byte at an index.
    SetByte(Pick, u8),
    /// Cut the input at an index.
    Truncate(Pick),
    /// Insert bytes at an index.
    Insert(Pick, Vec<u8>),
    /// Delete up to `n` bytes from an index.
    Delete(Pick, usize),
    /// Replace the tail from an index by the tail of another seed input
    /// from another index.
    Splice(Pick, Pick, Pick),
    /// Write a huge little-endian `u64` at an index (see [`HUGE_LENGTHS`]).
    HugeU64(Pick, Pick),
    /// Write a huge little-endian `u32` at an index.
    HugeU32(Pick, Pick),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (pick(), 0u8..8).prop_map(|(i, b)| Mutation::FlipBit(i, b)),
        (pick(), any::<u8>()).prop_map(|(i, v)| Mutation::SetByte(i, v)),
        pick().prop_map(Mutation::Truncate),
        (pick(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(i, v)| Mutation::Insert(i, v)),
        (pick(), 1usize..32).prop_map(|(i, n)| Mutation::Delete(i, n)),
        (pick(), pick(), pick()).prop_map(|(i, s, j)| Mutation::Splice(i, s, j)),
        (pick(), pick()).prop_map(|(i, v)| Mutation::HugeU64(i, v)),
        (pick(), pick()).prop_map(|(i, v)| Mutation::HugeU32(i, v)),
    ]
}

fn write_at(out: &mut Vec<u8>, at: usize, bytes: &[u8]) {
    for (k, b) in bytes.iter().enumerate() {
        match out.get_mut(at + k) {
            Some(slot) => *slot = *b,
            None => out.push(*b),
        }
    }
}

/// Applies `m` to `input`; `seeds` are the inputs a splice draws from.
pub fn apply(input: &mut Vec<u8>, m: &Mutation, seeds: &[Vec<u8>]) {
    let len = input.len();
    // An index into the input, or 0 for an empty one.
    let at = |i: &Pick| if len == 0 { 0 } else { i.index(len) };
    match m {
        Mutation::FlipBit(i, bit) => {
            if len > 0 {
                input[at(i)] ^= 1 << bit;
            }
        }
        Mutation::SetByte(i, v) => {
            if len > 0 {
                input[at(i)] = *v;
            }
        }
        Mutation::Truncate(i) => input.truncate(at(i)),
        Mutation::Insert(i, bytes) => {
            let pos = at(i);
            input.splice(pos..pos, bytes.iter().copied());
        }
        Mutation::Delete(i, n) => {
            let pos = at(i);
            let end = (pos + n).min(len);
            input.drain(pos..end);
        }
        Mutation::Splice(i, s, j) => {
            if seeds.is_empty() {
                return;
            }
            let other = &seeds[s.index(seeds.len())];
            let from = if other.is_empty() {
                0
            } else {
                j.index(other.len())
            };
            input.truncate(at(i));
            input.extend_from_slice(&other[from..]);
        }
        Mutation::HugeU64(i, v) => {
            let value = HUGE_LENGTHS[v.index(HUGE_LENGTHS.len())];
            write_at(input, at(i), &value.to_le_bytes());
        }
        Mutation::HugeU32(i, v) => {
            let value = HUGE_LENGTHS[v.index(HUGE_LENGTHS.len())];
            let value = u32::try_from(value).unwrap_or(u32::MAX);
            write_at(input, at(i), &value.to_le_bytes());
        }
    }
}

/// One to `max_mutations` mutations drawn from `mutation` and applied by
/// `apply_one` to one of `seeds` (which must not be empty).
fn mutated_by<M: std::fmt::Debug + Clone + 'static>(
    seeds: Vec<Vec<u8>>,
    max_mutations: usize,
    mutation: impl Strategy<Value = M>,
    apply_one: fn(&mut Vec<u8>, &M, &[Vec<u8>]),
) -> impl Strategy<Value = Vec<u8>> {
    assert!(!seeds.is_empty(), "mutated: no seed inputs");
    let seeds = std::sync::Arc::new(seeds);
    (
        pick(),
        prop::collection::vec(mutation, 1..=max_mutations.max(1)),
    )
        .prop_map(move |(pick, ms)| {
            let mut input = seeds[pick.index(seeds.len())].clone();
            for m in &ms {
                apply_one(&mut input, m, &seeds);
            }
            input
        })
}

/// One to `max_mutations` mutations of one of `seeds` (which must not be
/// empty).
pub fn mutated(seeds: Vec<Vec<u8>>, max_mutations: usize) -> impl Strategy<Value = Vec<u8>> {
    mutated_by(seeds, max_mutations, mutation(), apply)
}

/// Values a configuration number is replaced with by [`mutated_text`].
pub const AWKWARD_NUMBERS: [&str; 22] = [
    "0",
    "-0",
    "-1",
    "1e308",
    "-1e308",
    "1e309",
    "5e-324",
    "nan",
    "-nan",
    "inf",
    "-inf",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775807",
    "-9223372036854775808",
    "1000000000",
    "0.0",
    "1_000_000",
    "0x7fffffff",
    "1.",
];

/// A textual mutation of a configuration file.
#[derive(Debug, Clone)]
pub enum TextMutation {
    /// Replace the n-th number of the text by one of [`AWKWARD_NUMBERS`].
    Number(Pick, Pick),
    /// Drop a line.
    DropLine(Pick),
    /// Duplicate a line.
    DuplicateLine(Pick),
    /// A byte-level [`Mutation`].
    Bytes(Mutation),
}

/// Byte ranges of the numbers (a digit, then digits, `.`, `_`, `e`, `E`,
/// `+`, `-`) of `text`, with a leading `-` included.
fn number_spans(text: &[u8]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i < text.len() {
        let starts = text[i].is_ascii_digit()
            && (i == 0 || !(text[i - 1].is_ascii_alphanumeric() || text[i - 1] == b'_'));
        if starts {
            let begin = if i > 0 && text[i - 1] == b'-' {
                i - 1
            } else {
                i
            };
            let mut j = i + 1;
            while j < text.len()
                && (text[j].is_ascii_digit()
                    || matches!(text[j], b'.' | b'_' | b'e' | b'E' | b'+' | b'-'))
            {
                j += 1;
            }
            spans.push((begin, j));
            i = j;
        } else {
            i += 1;
        }
    }
    spans
}

fn line_spans(text: &[u8]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut start = 0;
    for (i, b) in text.iter().enumerate() {
        if *b == b'\n' {
            spans.push((start, i + 1));
            start = i + 1;
        }
    }
    if start < text.len() {
        spans.push((start, text.len()));
    }
    spans
}

/// Applies a textual mutation.
pub fn apply_text(input: &mut Vec<u8>, m: &TextMutation, seeds: &[Vec<u8>]) {
    match m {
        TextMutation::Number(n, v) => {
            let spans = number_spans(input);
            if spans.is_empty() {
                return;
            }
            let (a, b) = spans[n.index(spans.len())];
            let value = AWKWARD_NUMBERS[v.index(AWKWARD_NUMBERS.len())];
            input.splice(a..b, value.bytes());
        }
        TextMutation::DropLine(n) => {
            let lines = line_spans(input);
            if !lines.is_empty() {
                let (a, b) = lines[n.index(lines.len())];
                input.drain(a..b);
            }
        }
        TextMutation::DuplicateLine(n) => {
            let lines = line_spans(input);
            if !lines.is_empty() {
                let (a, b) = lines[n.index(lines.len())];
                let line = input[a..b].to_vec();
                input.splice(b..b, line);
            }
        }
        TextMutation::Bytes(m) => apply(input, m, seeds),
    }
}

fn text_mutation() -> impl Strategy<Value = TextMutation> {
    prop_oneof![
        4 => (pick(), pick()).prop_map(|(n, v)| TextMutation::Number(n, v)),
        1 => pick().prop_map(TextMutation::DropLine),
        1 => pick().prop_map(TextMutation::DuplicateLine),
        2 => mutation().prop_map(TextMutation::Bytes),
    ]
}

/// One to `max_mutations` textual mutations of one of `seeds`.
pub fn mutated_text(seeds: Vec<Vec<u8>>, max_mutations: usize) -> impl Strategy<Value = Vec<u8>> {
    mutated_by(seeds, max_mutations, text_mutation(), apply_text)
}

/// A global allocator that refuses (returns null for) any allocation of
/// more than `max_single` bytes and any allocation that would take the
/// live heap above `max_live` bytes; Rust then aborts with "memory
/// allocation of N bytes failed". Declare it in a fuzz test binary:
///
/// ```ignore
/// #[global_allocator]
/// static ALLOC: fuzz_support::CappedAlloc = fuzz_support::CappedAlloc::new(1 << 28, 1 << 30);
/// ```
#[derive(Debug)]
pub struct CappedAlloc {
    max_single: usize,
    max_live: usize,
    live: AtomicUsize,
}

impl CappedAlloc {
    /// Caps of one allocation and of the live heap, bytes.
    pub const fn new(max_single: usize, max_live: usize) -> Self {
        Self {
            max_single,
            max_live,
            live: AtomicUsize::new(0),
        }
    }

    fn admit(&self, size: usize) -> bool {
        if size > self.max_single {
            return false;
        }
        let before = self.live.fetch_add(size, Ordering::Relaxed);
        if before.saturating_add(size) > self.max_live {
            self.live.fetch_sub(size, Ordering::Relaxed);
            return false;
        }
        true
    }
}

// The one unsafe block of the fuzz tests: forwarding to the system
// allocator after the size checks.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CappedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !self.admit(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract.
        let p = unsafe { System.alloc(layout) };
        if p.is_null() {
            self.live.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        self.live.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` was allocated by `alloc` with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !self.admit(new_size - old) {
            return std::ptr::null_mut();
        }
        if new_size > self.max_single {
            self.live
                .fetch_sub(new_size.saturating_sub(old), Ordering::Relaxed);
            return std::ptr::null_mut();
        }
        // SAFETY: the caller upholds `GlobalAlloc::realloc`'s contract.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if p.is_null() {
            if new_size > old {
                self.live.fetch_sub(new_size - old, Ordering::Relaxed);
            }
        } else if new_size < old {
            self.live.fetch_sub(old - new_size, Ordering::Relaxed);
        }
        p
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn text_mutations_find_numbers_and_lines() {
        let text = b"a = 12\nb = -3.5e2\nname = \"x1\"\n";
        assert_eq!(number_spans(text), vec![(4, 6), (11, 17)]);
        assert_eq!(line_spans(text).len(), 3);
        let mut t = text.to_vec();
        apply_text(
            &mut t,
            &TextMutation::Number(Pick(1u64 << 63), Pick(0)),
            &[],
        );
        assert_eq!(t, b"a = 12\nb = 0\nname = \"x1\"\n");
    }

    #[test]
    fn huge_u64_overwrites_and_extends() {
        let mut v = vec![0u8; 4];
        apply(&mut v, &Mutation::HugeU64(Pick(0), Pick(0)), &[]);
        assert_eq!(v, vec![0xff; 8]);
    }
}
