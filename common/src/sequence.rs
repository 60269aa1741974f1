//! The bit layout of the sequence numbers in the header of an actor's transition batches
//! (`wire`): the low [`COUNTER_BITS`] count the actor's messages from 0, the high
//! [`INCARNATION_BITS`] hold its incarnation, the time it started in seconds (mod 2^24). The
//! replay service tells a restarted actor (a new incarnation) from a late or repeated message of
//! its previous life (same incarnation, counter not above the last one), and counts the messages
//! missing between two it received (gaps).
//!
//! | bits   | field       |
//! |-------:|-------------|
//! | 63..40 | incarnation |
//! | 39..0  | counter     |

/// Bits of a sequence number that count messages.
pub const COUNTER_BITS: u32 = 40;
/// Bits of a sequence number that hold the incarnation.
pub const INCARNATION_BITS: u32 = 64 - COUNTER_BITS;

const COUNTER_MASK: u64 = (1 << COUNTER_BITS) - 1;
const INCARNATION_MASK: u64 = (1 << INCARNATION_BITS) - 1;

/// The first sequence number of an actor started at `unix_ms` (counter 0).
pub fn first(unix_ms: u64) -> u64 {
    ((unix_ms / 1000) & INCARNATION_MASK) << COUNTER_BITS
}

/// The incarnation part of a sequence number.
pub fn incarnation(sequence: u64) -> u64 {
    sequence >> COUNTER_BITS
}

/// The counter part of a sequence number.
pub fn counter(sequence: u64) -> u64 {
    sequence & COUNTER_MASK
}

/// The sequence number of `counter` in `incarnation` (both cut to their bits).
pub fn compose(incarnation: u64, counter: u64) -> u64 {
    ((incarnation & INCARNATION_MASK) << COUNTER_BITS) | (counter & COUNTER_MASK)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_splits_and_composes() {
        // 2026-12-17 06:00:00 UTC.
        let ms = 1_797_487_200_000;
        let s = first(ms);
        assert_eq!(counter(s), 0);
        assert_eq!(incarnation(s), (ms / 1000) & 0xFF_FFFF);
        assert_eq!(compose(incarnation(s), 41), s + 41);
        assert_eq!(counter(s + 41), 41);
        assert_eq!(incarnation(s + 41), incarnation(s));
        // The counter's top bit stays within it; the incarnation wraps after 2^24 s (194 days).
        assert_eq!(counter(compose(3, COUNTER_MASK)), COUNTER_MASK);
        assert_eq!(incarnation(compose(3, COUNTER_MASK)), 3);
        assert_eq!(incarnation(first((1 << 24) * 1000 + 5000)), 5);
        assert_eq!(COUNTER_BITS + INCARNATION_BITS, 64);
    }
}
