//! The transition record ([`TRANSITION_BYTES`] bytes): the one definition of a transition's
//! bytes, inside `Transitions` and `SampleBatch` payloads and in the replay service's files.

use super::bytes::{Reader, flag, put_f32s};
use super::error::WireError;
use super::header::TRANSITION_BYTES;
use super::message::Limits;
use crate::transition::Transition;

/// Appends one transition record ([`TRANSITION_BYTES`], the layout in [`wire`](super)'s
/// table): the one definition of a transition's bytes, used on the wire and in the replay
/// service's files.
pub fn put_transition(out: &mut Vec<u8>, t: &Transition) {
    write_transition(t, out);
}

/// Reads one transition record written by [`put_transition`]: exactly [`TRANSITION_BYTES`]
/// bytes, checked as on the wire (flags, the action below `num_actions`, finite floats).
pub fn read_transition_record(bytes: &[u8], num_actions: u8) -> Result<Transition, WireError> {
    if bytes.len() != TRANSITION_BYTES {
        return Err(WireError::LengthMismatch {
            declared: TRANSITION_BYTES,
            actual: bytes.len(),
        });
    }
    let limits = Limits {
        num_actions,
        ..Limits::default()
    };
    read_transition(&mut Reader::new(bytes), &limits, 0)
}

pub(super) fn write_transition(t: &Transition, out: &mut Vec<u8>) {
    put_f32s(out, &t.state);
    put_f32s(out, &t.next_state);
    out.extend_from_slice(&t.reward.to_le_bytes());
    out.push(t.action);
    out.push(u8::from(t.done));
    out.push(t.bootstrap_steps);
    out.push(t.prev_action.map_or(0, |a| a + 1));
    out.extend_from_slice(&t.actor.to_le_bytes());
    out.extend_from_slice(&t.step.to_le_bytes());
    out.extend_from_slice(&t.episode.to_le_bytes());
    out.extend_from_slice(&t.policy_version.to_le_bytes());
}

pub(super) fn read_transition(
    r: &mut Reader<'_>,
    limits: &Limits,
    index: usize,
) -> Result<Transition, WireError> {
    r.need(TRANSITION_BYTES)?;
    let state = r.latent("state", index)?;
    let next_state = r.latent("next_state", index)?;
    let reward = r.f32()?;
    if !reward.is_finite() {
        return Err(WireError::NonFinite {
            field: "reward",
            index,
        });
    }
    let action = r.u8()?;
    if action >= limits.num_actions {
        return Err(WireError::ActionOutOfRange {
            action,
            num_actions: limits.num_actions,
            index,
        });
    }
    let done = match r.u8()? {
        0 => false,
        1 => true,
        value => return Err(flag("done", value, index)),
    };
    let bootstrap_steps = r.u8()?;
    if bootstrap_steps == 0 {
        return Err(flag("bootstrap_steps", 0, index));
    }
    let prev_action = match r.u8()? {
        0 => None,
        value if value - 1 < limits.num_actions => Some(value - 1),
        value => return Err(flag("prev_action", value, index)),
    };
    let actor = r.u32()?;
    let step = r.u32()?;
    let episode = r.u64()?;
    let policy_version = r.u64()?;
    Ok(Transition {
        state,
        action,
        prev_action,
        reward,
        next_state,
        done,
        bootstrap_steps,
        actor,
        episode,
        step,
        policy_version,
    })
}
