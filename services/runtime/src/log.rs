//! Logging that can neither block nor stop a process.
//!
//! * **Never blocks**: lines go through tracing-appender's bounded queue to a writer thread
//!   (lossy: when the reader of stderr falls behind, lines are dropped and counted, not waited
//!   for).
//! * **Never stops**: a failed write (closed pipe, full disk) is counted and the line dropped
//!   ([`Forgiving`]); nothing in the log path panics or returns the error to the process.
//! * **Never floods**: the same line (the same statement with the same text, numbers aside: a
//!   word with a digit in it does not count) passes at most [`BURST`] times per [`WINDOW_NS`];
//!   the rest are counted and summarised in one line when the window is over
//!   ("412117 more like this in the last 1.0 s: ...", [`RepeatLimit`]), written before the next
//!   line that passes, or at exit ([`flush_summaries`]).
//!
//! ```
//! use microhand_runtime::log::{Limiter, BURST, WINDOW_NS};
//! let mut l = Limiter::default();
//! let key = 0x1000;
//! for _ in 0..BURST {
//!     assert!(l.admit(key, 0, || "the same warning"));
//! }
//! assert!(!l.admit(key, 1, || "the same warning"));
//! assert!(!l.admit(key, 2, || "the same warning"));
//! // A window later: the summary of the two suppressed, and the statement passes again.
//! let mut summaries = Vec::new();
//! l.take_summaries(WINDOW_NS, |n, s, text| summaries.push((n, s, text.to_string())));
//! assert_eq!(summaries, vec![(2, 1.0, "the same warning".to_string())]);
//! assert!(l.admit(key, WINDOW_NS, || "the same warning"));
//! ```

use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tracing::{Event, Metadata};
use tracing_subscriber::layer::{Context, Filter};

/// Lines one log statement may write per window.
pub const BURST: u32 = 10;
/// The rate-limit window, ns.
pub const WINDOW_NS: u64 = 1_000_000_000;
/// Log statements tracked at once (the oldest quiet one is reused beyond).
const SLOTS: usize = 64;
/// Bytes of a suppressed line's text kept for its summary.
const TEXT: usize = 160;

static WRITE_FAILURES: AtomicU64 = AtomicU64::new(0);
static SUPPRESSED: AtomicU64 = AtomicU64::new(0);

/// Log writes that failed (closed pipe, full disk) since start: each line dropped.
pub fn write_failures() -> u64 {
    WRITE_FAILURES.load(Ordering::Relaxed)
}

/// Log lines suppressed by the rate limit since start (each counted in a summary).
pub fn suppressed() -> u64 {
    SUPPRESSED.load(Ordering::Relaxed)
}

/// A writer whose failures are counted and swallowed: the log's consumer never sees an error
/// (tracing-appender's worker would otherwise report a failed flush on stderr, which panics
/// when stderr is the closed pipe).
#[derive(Debug)]
pub struct Forgiving<W>(pub W);

impl<W: Write> Write for Forgiving<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.0.write_all(buf).is_err() {
            WRITE_FAILURES.fetch_add(1, Ordering::Relaxed);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = self.0.flush();
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    key: usize,
    window_start_ns: u64,
    passed: u32,
    /// Suppressed in the current window.
    suppressed: u64,
    /// Suppressed in closed windows, not yet summarised, and the time they span, ns.
    pending: u64,
    pending_ns: u64,
    text: [u8; TEXT],
    text_len: usize,
}

impl Default for Slot {
    fn default() -> Self {
        Self {
            key: 0,
            window_start_ns: 0,
            passed: 0,
            suppressed: 0,
            pending: 0,
            pending_ns: 0,
            text: [0; TEXT],
            text_len: 0,
        }
    }
}

impl Slot {
    /// Closes the window if it is over at `now_ns` (its suppressed lines become pending).
    fn roll(&mut self, now_ns: u64) {
        let age = now_ns.saturating_sub(self.window_start_ns);
        if age >= WINDOW_NS {
            if self.suppressed > 0 {
                self.pending += self.suppressed;
                self.pending_ns += age;
                self.suppressed = 0;
            }
            self.window_start_ns = now_ns;
            self.passed = 0;
        }
    }

    fn busy(&self) -> bool {
        self.suppressed > 0 || self.pending > 0
    }
}

/// The rate limit's bookkeeping, pure (the time is an argument): per log statement (`key`), how
/// many passed and how many were suppressed in its current window.
#[derive(Debug, Clone)]
pub struct Limiter {
    slots: [Slot; SLOTS],
}

impl Default for Limiter {
    fn default() -> Self {
        Self {
            slots: [Slot::default(); SLOTS],
        }
    }
}

impl Limiter {
    /// Whether statement `key` may write a line at `now_ns`; `text` (its message) is asked for
    /// only at the first suppression, for the summary.
    pub fn admit<'a>(&mut self, key: usize, now_ns: u64, text: impl FnOnce() -> &'a str) -> bool {
        let i = match self.slots.iter().position(|s| s.key == key) {
            Some(i) => i,
            None => {
                // A free slot, else the one quiet longest (never one with a count to report).
                let Some(i) = self
                    .slots
                    .iter()
                    .enumerate()
                    .filter(|(_, s)| !s.busy())
                    .min_by_key(|(_, s)| (s.key != 0, s.window_start_ns))
                    .map(|(i, _)| i)
                else {
                    return true;
                };
                self.slots[i] = Slot {
                    key,
                    window_start_ns: now_ns,
                    ..Slot::default()
                };
                i
            }
        };
        let s = &mut self.slots[i];
        s.roll(now_ns);
        if s.passed < BURST {
            s.passed += 1;
            return true;
        }
        if !s.busy() {
            let t = text();
            let mut n = t.len().min(TEXT);
            while !t.is_char_boundary(n) {
                n -= 1;
            }
            s.text[..n].copy_from_slice(&t.as_bytes()[..n]);
            s.text_len = n;
        }
        s.suppressed += 1;
        SUPPRESSED.fetch_add(1, Ordering::Relaxed);
        false
    }

    /// Hands each statement with suppressed lines in windows over at `now_ns` to `f` (count,
    /// time they span in s, its message); `u64::MAX` hands every count (at exit).
    pub fn take_summaries(&mut self, now_ns: u64, mut f: impl FnMut(u64, f64, &str)) {
        for s in self.slots.iter_mut() {
            if now_ns == u64::MAX && s.suppressed > 0 {
                s.pending += s.suppressed;
                s.suppressed = 0;
            } else {
                s.roll(now_ns);
            }
            if s.pending > 0 {
                let text = std::str::from_utf8(&s.text[..s.text_len]).unwrap_or("");
                let secs = if s.pending_ns == 0 {
                    WINDOW_NS as f64 * 1e-9
                } else {
                    s.pending_ns as f64 * 1e-9
                };
                f(s.pending, secs, text);
                s.pending = 0;
                s.pending_ns = 0;
            }
        }
    }
}

/// The shared state of [`RepeatLimit`] and [`Summarising`].
pub type Shared = Arc<Mutex<Limiter>>;

/// A per-layer filter: the rate limit of [`Limiter`] by callsite.
#[derive(Debug, Clone)]
pub struct RepeatLimit(pub Shared);

/// Collects an event's text (message, then `name=value` fields) into a fixed buffer, and hashes
/// it without the words that hold a digit (sequence numbers, CRCs, times): the key of "the same
/// line". No allocation.
struct LineKey {
    buf: [u8; TEXT],
    len: usize,
    hash: u64,
    word: u64,
    word_has_digit: bool,
}

impl LineKey {
    fn new(callsite: usize) -> Self {
        Self {
            buf: [0; TEXT],
            len: 0,
            hash: 0xcbf2_9ce4_8422_2325 ^ callsite as u64,
            word: 0,
            word_has_digit: false,
        }
    }

    fn end_word(&mut self) {
        if !self.word_has_digit {
            self.hash = (self.hash ^ self.word).wrapping_mul(0x0100_0000_01b3);
        }
        self.word = 0;
        self.word_has_digit = false;
    }

    fn byte(&mut self, b: u8) {
        if b.is_ascii_alphanumeric() || b == b'.' || b == b'_' {
            self.word_has_digit |= b.is_ascii_digit();
            self.word = (self.word ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        } else {
            self.end_word();
            self.hash = (self.hash ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }

    fn key(mut self) -> (usize, Self) {
        self.end_word();
        // 0 marks a free slot.
        ((self.hash as usize).max(1), self)
    }

    fn text(&self) -> &str {
        std::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }
}

impl std::fmt::Write for LineKey {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        for b in s.bytes() {
            self.byte(b);
        }
        for c in s.chars() {
            let mut b = [0u8; 4];
            let e = c.encode_utf8(&mut b);
            if self.len + e.len() > TEXT {
                break;
            }
            self.buf[self.len..self.len + e.len()].copy_from_slice(e.as_bytes());
            self.len += e.len();
        }
        Ok(())
    }
}

impl tracing::field::Visit for LineKey {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = std::fmt::write(self, format_args!("{value:?}"));
        } else {
            let _ = std::fmt::write(self, format_args!(" {}={value:?}", field.name()));
        }
    }
}

impl<S> Filter<S> for RepeatLimit {
    fn enabled(&self, _meta: &Metadata<'_>, _cx: &Context<'_, S>) -> bool {
        true
    }

    fn event_enabled(&self, event: &Event<'_>, _cx: &Context<'_, S>) -> bool {
        let callsite = event.metadata() as *const Metadata<'_> as usize;
        let mut line = LineKey::new(callsite);
        event.record(&mut line);
        let (key, line) = line.key();
        let now = microhand_types::time::monotonic_ns();
        let Ok(mut l) = self.0.lock() else {
            return true;
        };
        l.admit(key, now, || line.text())
    }
}

/// A writer factory that writes the pending summaries of [`RepeatLimit`] before each line.
#[derive(Debug, Clone)]
pub struct Summarising<M> {
    inner: M,
    shared: Shared,
}

impl<M> Summarising<M> {
    /// Around `inner`, with the limiter's state.
    pub fn new(inner: M, shared: Shared) -> Self {
        Self { inner, shared }
    }
}

fn write_summaries(shared: &Shared, w: &mut dyn Write, now_ns: u64) {
    let Ok(mut l) = shared.lock() else {
        return;
    };
    l.take_summaries(now_ns, |n, secs, text| {
        let mut stamp = String::new();
        let _ = tracing_subscriber::fmt::time::FormatTime::format_time(
            &tracing_subscriber::fmt::time::SystemTime,
            &mut tracing_subscriber::fmt::format::Writer::new(&mut stamp),
        );
        let _ = writeln!(
            w,
            "{stamp}  WARN {n} more like this in the last {secs:.1} s: {text}"
        );
    });
}

impl<'a, M: tracing_subscriber::fmt::MakeWriter<'a>> tracing_subscriber::fmt::MakeWriter<'a>
    for Summarising<M>
{
    type Writer = M::Writer;

    fn make_writer(&'a self) -> Self::Writer {
        let mut w = self.inner.make_writer();
        write_summaries(&self.shared, &mut w, microhand_types::time::monotonic_ns());
        w
    }
}

static GLOBAL: std::sync::OnceLock<(Shared, tracing_appender::non_blocking::NonBlocking)> =
    std::sync::OnceLock::new();

/// Remembers the process's limiter and writer, for [`flush_summaries`].
pub(crate) fn set_global(shared: Shared, writer: tracing_appender::non_blocking::NonBlocking) {
    let _ = GLOBAL.set((shared, writer));
}

/// Writes every pending summary now, whether or not its window is over (at exit).
pub fn flush_summaries() {
    if let Some((shared, writer)) = GLOBAL.get() {
        let mut w = writer.clone();
        write_summaries(shared, &mut w, u64::MAX);
    }
}

/// Lines the non-blocking queue dropped because its reader fell behind, since start.
pub fn queue_dropped() -> u64 {
    GLOBAL
        .get()
        .map_or(0, |(_, w)| w.error_counter().dropped_lines() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_of_one_statement_passes_a_burst_then_one_summary_per_window() {
        let mut l = Limiter::default();
        let mut passed = 0;
        let mut summaries = Vec::new();
        // 100,000 in 2 s from one statement, and another statement now and then.
        for i in 0..100_000u64 {
            let now = i * 20_000;
            l.take_summaries(now, |n, _, t| summaries.push((n, t.to_string())));
            if l.admit(1, now, || "flood") {
                passed += 1;
            }
            if i % 10_000 == 0 {
                assert!(
                    l.admit(2, now, || "other"),
                    "another statement is not limited"
                );
            }
        }
        l.take_summaries(u64::MAX, |n, _, t| summaries.push((n, t.to_string())));
        assert_eq!(passed, 2 * BURST as u64);
        assert_eq!(summaries.len(), 2);
        let total: u64 = summaries.iter().map(|s| s.0).sum();
        assert_eq!(total + passed, 100_000, "every line passed or counted");
        assert!(summaries.iter().all(|s| s.1 == "flood"));
    }

    #[test]
    fn many_statements_never_lose_a_count() {
        let mut l = Limiter::default();
        let mut suppressed = 0;
        for k in 1..=200usize {
            for _ in 0..(BURST + 3) {
                if !l.admit(k, 0, || "x") {
                    suppressed += 1;
                }
            }
        }
        let mut counted = 0;
        l.take_summaries(WINDOW_NS, |n, _, _| counted += n);
        assert_eq!(counted, suppressed);
    }

    #[test]
    fn the_same_line_is_the_same_text_but_for_its_numbers() {
        use std::fmt::Write as _;
        let key = |text: &str| {
            let mut k = LineKey::new(7);
            k.write_str(text).unwrap();
            k.key().0
        };
        let a = key("rejected error=sequence 143832 is not after 18446744073709551615");
        let b = key("rejected error=sequence 9 is not after 12");
        let c = key("rejected error=CRC mismatch: datagram says 0x1a2b3c4d");
        let d = key("rejected error=CRC mismatch: datagram says 0x99ffee00");
        assert_eq!(a, b);
        assert_eq!(c, d);
        assert_ne!(a, c);
        let mut k = LineKey::new(8);
        k.write_str("rejected error=sequence 9 is not after 12")
            .unwrap();
        assert_ne!(k.key().0, b, "another statement");
    }

    #[test]
    fn a_failed_write_is_counted_and_reported_as_written() {
        struct Closed;
        impl Write for Closed {
            fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
                Err(std::io::Error::from(std::io::ErrorKind::BrokenPipe))
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Err(std::io::Error::from(std::io::ErrorKind::BrokenPipe))
            }
        }
        let before = write_failures();
        let mut w = Forgiving(Closed);
        assert_eq!(w.write(b"line\n").unwrap(), 5);
        w.flush().unwrap();
        assert_eq!(write_failures(), before + 1);
    }
}
