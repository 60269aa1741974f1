//! The little-endian primitives: the writers' helpers and the bounds-checked reader.

use super::error::WireError;
use super::message::Limits;
use crate::transition::LATENT_DIM;

pub(super) fn put_count(out: &mut Vec<u8>, count: usize) {
    let count = u32::try_from(count).expect("wire list longer than u32::MAX items");
    out.extend_from_slice(&count.to_le_bytes());
}

pub(super) fn put_f32s(out: &mut Vec<u8>, xs: &[f32]) {
    for x in xs {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// u32 → usize without a cast that could truncate (saturates on 16-bit targets).
pub(super) fn widen(x: u32) -> usize {
    usize::try_from(x).unwrap_or(usize::MAX)
}

/// A cursor over a payload; every read is bounds-checked.
pub(super) struct Reader<'a> {
    pub(super) rest: &'a [u8],
    /// Payload size, for error messages.
    pub(super) total: usize,
}

impl<'a> Reader<'a> {
    pub(super) fn new(payload: &'a [u8]) -> Self {
        Reader {
            rest: payload,
            total: payload.len(),
        }
    }

    pub(super) fn consumed(&self) -> usize {
        self.total - self.rest.len()
    }

    /// Fails with `Truncated` unless `n` more bytes are present.
    pub(super) fn need(&self, n: usize) -> Result<(), WireError> {
        if self.rest.len() < n {
            Err(WireError::Truncated {
                needed: self.consumed().saturating_add(n),
                available: self.total,
            })
        } else {
            Ok(())
        }
    }

    pub(super) fn array<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        self.need(N)?;
        let (head, rest) = self
            .rest
            .split_first_chunk::<N>()
            .ok_or(WireError::Truncated {
                needed: N,
                available: 0,
            })?;
        self.rest = rest;
        Ok(*head)
    }

    pub(super) fn bytes(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        self.need(n)?;
        let (head, rest) = self.rest.split_at(n);
        self.rest = rest;
        Ok(head)
    }

    pub(super) fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.array::<1>()?[0])
    }

    pub(super) fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    pub(super) fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    pub(super) fn f32(&mut self) -> Result<f32, WireError> {
        Ok(f32::from_le_bytes(self.array()?))
    }

    pub(super) fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array()?))
    }

    /// Reads a u32 item count and checks it against `max_items` and against the bytes left,
    /// which must be exactly `count * item_bytes` (every list ends its payload). Nothing is
    /// allocated before these checks pass.
    pub(super) fn count(&mut self, limits: &Limits, item_bytes: usize) -> Result<usize, WireError> {
        let count = widen(self.u32()?);
        if count > limits.max_items {
            return Err(WireError::TooManyItems {
                count,
                max: limits.max_items,
            });
        }
        let list = count.saturating_mul(item_bytes);
        self.need(list)?;
        if self.rest.len() > list {
            return Err(WireError::LengthMismatch {
                declared: self.consumed() + list,
                actual: self.total,
            });
        }
        Ok(count)
    }

    pub(super) fn latent(
        &mut self,
        field: &'static str,
        index: usize,
    ) -> Result<[f32; LATENT_DIM], WireError> {
        let raw = self.bytes(LATENT_DIM * 4)?;
        let mut out = [0.0f32; LATENT_DIM];
        for (x, chunk) in out.iter_mut().zip(raw.chunks_exact(4)) {
            let mut b = [0u8; 4];
            b.copy_from_slice(chunk);
            *x = f32::from_le_bytes(b);
            if !x.is_finite() {
                return Err(WireError::NonFinite { field, index });
            }
        }
        Ok(out)
    }
}

pub(super) fn flag(field: &'static str, value: u8, index: usize) -> WireError {
    WireError::BadFlag {
        field,
        value,
        index,
    }
}
