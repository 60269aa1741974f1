//! Why a message is rejected, and the counters of accepted and rejected messages.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::header::{HEADER_BYTES, Kind};

/// Why a message was rejected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Fewer bytes than a header.
    #[error("message too short: {len} bytes, the header alone is {HEADER_BYTES}")]
    TooShort {
        /// Bytes received.
        len: usize,
    },
    /// The first four bytes are not [`MAGIC`](super::MAGIC).
    #[error("bad magic {found:02x?}, expected \"LDRV\"")]
    BadMagic {
        /// The four bytes found.
        found: [u8; 4],
    },
    /// A wire version this build does not speak.
    #[error("unsupported wire version {found}, this build speaks {supported}")]
    UnsupportedVersion {
        /// Version in the header.
        found: u16,
        /// [`WIRE_VERSION`](super::WIRE_VERSION).
        supported: u16,
    },
    /// The header's kind byte names no [`Kind`].
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    /// A typed decoder got another kind of message.
    #[error("expected a {expected} message, got {found}")]
    WrongKind {
        /// The kind the decoder handles.
        expected: Kind,
        /// The kind in the header.
        found: Kind,
    },
    /// A declared length disagrees with the bytes present: in the header, `declared` is
    /// `payload_len` and `actual` the bytes after the header; inside a payload, `declared` is
    /// the size its counts imply and `actual` the payload's size (trailing bytes).
    #[error("length mismatch: {declared} bytes declared, {actual} present")]
    LengthMismatch {
        /// Length declared (or implied by counts).
        declared: usize,
        /// Length present.
        actual: usize,
    },
    /// The message is larger than [`Limits::max_bytes`](super::Limits::max_bytes).
    #[error("message of {len} bytes exceeds the limit of {max}")]
    TooLarge {
        /// Size of the message, header included.
        len: usize,
        /// [`Limits::max_bytes`](super::Limits::max_bytes).
        max: usize,
    },
    /// More items than [`Limits::max_items`](super::Limits::max_items).
    #[error("{count} items exceed the limit of {max}")]
    TooManyItems {
        /// Item count in the message.
        count: usize,
        /// [`Limits::max_items`](super::Limits::max_items).
        max: usize,
    },
    /// A NaN or infinity.
    #[error("non-finite {field} in item {index}")]
    NonFinite {
        /// The field (`state`, `next_state`, `reward`, `probability`, `weight`, `priority`).
        field: &'static str,
        /// Index of the item in the message.
        index: usize,
    },
    /// A transition's action is not in the action set.
    #[error("action {action} out of range for {num_actions} actions in item {index}")]
    ActionOutOfRange {
        /// The action found.
        action: u8,
        /// [`Limits::num_actions`](super::Limits::num_actions).
        num_actions: u8,
        /// Index of the item in the message.
        index: usize,
    },
    /// A flag or reserved byte with a value it may not have (`done` not 0/1, a reserved byte
    /// not 0, `bootstrap_steps` 0).
    #[error("bad {field} value {value} in item {index}")]
    BadFlag {
        /// The field (`header.flags`, `done`, `bootstrap_steps`, `prev_action` (above
        /// `num_actions`), `weights.reserved`).
        field: &'static str,
        /// The value found.
        value: u8,
        /// Index of the item in the message (0 for fields outside an item list).
        index: usize,
    },
    /// The payload ends before what its counts or lengths announce.
    #[error("payload truncated: {needed} bytes needed, {available} present")]
    Truncated {
        /// Payload bytes the counts imply (saturating).
        needed: usize,
        /// Payload bytes present.
        available: usize,
    },
}

impl WireError {
    /// A stable snake_case name of the variant, for counters ([`WireStats`]).
    pub fn reason(&self) -> &'static str {
        match self {
            WireError::TooShort { .. } => "too_short",
            WireError::BadMagic { .. } => "bad_magic",
            WireError::UnsupportedVersion { .. } => "unsupported_version",
            WireError::UnknownKind(_) => "unknown_kind",
            WireError::WrongKind { .. } => "wrong_kind",
            WireError::LengthMismatch { .. } => "length_mismatch",
            WireError::TooLarge { .. } => "too_large",
            WireError::TooManyItems { .. } => "too_many_items",
            WireError::NonFinite { .. } => "non_finite",
            WireError::ActionOutOfRange { .. } => "action_out_of_range",
            WireError::BadFlag { .. } => "bad_flag",
            WireError::Truncated { .. } => "truncated",
        }
    }
}

/// Counters of decoded messages for a service's status JSON.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct WireStats {
    /// Messages that decoded.
    pub accepted: u64,
    /// Messages rejected, all reasons together.
    pub rejected: u64,
    /// Rejections by [`WireError::reason`].
    pub rejected_by_reason: BTreeMap<String, u64>,
}

impl WireStats {
    /// Counts one accepted message.
    pub fn accept(&mut self) {
        self.accepted += 1;
    }

    /// Counts one rejected message under its reason.
    pub fn reject(&mut self, err: &WireError) {
        self.reject_many(err.reason(), 1);
    }

    /// Counts one message that decoded but cannot be used, under `reason` (e.g.
    /// `actor_mismatch`, `stale_request`).
    pub fn reject_as(&mut self, reason: &str) {
        self.reject_many(reason, 1);
    }

    /// Counts `n` messages dropped, or refused, under `reason` (e.g. `queue_full`).
    pub fn reject_many(&mut self, reason: &str, n: u64) {
        self.rejected += n;
        *self
            .rejected_by_reason
            .entry(reason.to_owned())
            .or_insert(0) += n;
    }

    /// Counts a decoding result: accepted if `Ok`, rejected by reason if `Err`.
    pub fn record<T>(&mut self, result: &Result<T, WireError>) {
        match result {
            Ok(_) => self.accept(),
            Err(e) => self.reject(e),
        }
    }
}

impl TryFrom<u8> for Kind {
    type Error = WireError;

    fn try_from(byte: u8) -> Result<Kind, WireError> {
        Kind::from_u8(byte).ok_or(WireError::UnknownKind(byte))
    }
}
