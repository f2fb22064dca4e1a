//! The action source's side of a recovery: when the servo holds the arm off its observation
//! pose ([`ExecPhase::Holding`], after an interrupted action), the source asks for an
//! [`ActionKind::Recover`](shared_types::ActionKind::Recover) with a fresh seq and waits for its
//! outcome. The inference process and the expert share this.

use hitch_bus::{PublishError, Publisher};
use shared_types::{ActionV2, ExecOutcome, ExecPhase, ExecutionStatusV2};

/// Refusals in a row after which the source gives up.
pub const MAX_REFUSALS: u32 = 5;

/// A recovery asked of the servo of incarnation `servo`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Recovery {
    pub seq: u64,
    pub t_ns: u64,
    pub servo: u64,
}

/// What became of it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RecoveryPoll {
    Pending,
    /// Back at the observation pose: wait for the servo's settle after `seq`.
    Done(u64),
    /// Turned down (the link down, the arm not yet at rest): ask again once the servo holds.
    Refused(String),
    /// Refused [`MAX_REFUSALS`] times in a row, or no outcome in time: the episode stops.
    GiveUp(String),
    /// Another servo incarnation answers now: look at its status afresh.
    ServoRestarted,
}

/// What a source does after one poll of its recovery.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Then {
    Pending,
    /// Wait for the servo's settle: after the recovery's seq when it is done, afresh (None) when
    /// it was turned down or another servo answers.
    WaitSettled(Option<u64>),
    /// The episode stops, for this reason.
    Stop(String),
}

impl RecoveryPoll {
    /// The next step of the source `source` (`hitch-<source>` in its log line for a refusal).
    pub fn then(self, source: &str) -> Then {
        match self {
            RecoveryPoll::Pending => Then::Pending,
            RecoveryPoll::Done(seq) => Then::WaitSettled(Some(seq)),
            RecoveryPoll::Refused(why) => {
                eprintln!("hitch-{source}: {why}: asking again once the servo holds");
                Then::WaitSettled(None)
            }
            RecoveryPoll::ServoRestarted => Then::WaitSettled(None),
            RecoveryPoll::GiveUp(why) => Then::Stop(why),
        }
    }
}

impl Recovery {
    /// Asks for a recovery when `status` (published after `t_start_ns`) says the servo holds;
    /// the seq continues after whatever the servo handled.
    pub fn ask_if_holding(actions: &mut Publisher<ActionV2>, status: Option<&ExecutionStatusV2>, t_start_ns: u64, now_ns: u64) -> Option<Result<Recovery, PublishError>> {
        let s = status.filter(|s| ExecPhase::from_u32(s.phase) == ExecPhase::Holding && s.header.t_publish_ns > t_start_ns)?;
        actions.resume_after(s.action_seq.max(s.last_completed_action_seq));
        Some(actions.publish(|m| m.set_recover(now_ns)).map(|seq| Recovery { seq, t_ns: now_ns, servo: s.header.incarnation }))
    }

    /// Its outcome in `status`; `refusals` counts the refusals in a row (reset on success).
    pub fn poll(&self, status: Option<&ExecutionStatusV2>, now_ns: u64, timeout_ns: u64, refusals: &mut u32) -> RecoveryPoll {
        let ours = status.filter(|s| s.action_seq == self.seq && s.header.incarnation == self.servo);
        match ours.map(|s| ExecOutcome::from_u32(s.outcome)) {
            Some(ExecOutcome::Done) => {
                *refusals = 0;
                RecoveryPoll::Done(self.seq)
            }
            Some(o @ (ExecOutcome::Rejected | ExecOutcome::Failed)) => {
                let why = format!("servo: recovery {} {o:?} ({})", self.seq, ours.map(|s| s.detail.as_str().to_string()).unwrap_or_default());
                *refusals += 1;
                if *refusals >= MAX_REFUSALS {
                    RecoveryPoll::GiveUp(why)
                } else {
                    RecoveryPoll::Refused(why)
                }
            }
            _ if status.is_some_and(|s| s.header.incarnation != self.servo) => RecoveryPoll::ServoRestarted,
            _ if now_ns.saturating_sub(self.t_ns) > timeout_ns => RecoveryPoll::GiveUp(format!("servo: no outcome for recovery {} within {} ms", self.seq, timeout_ns / 1_000_000)),
            _ => RecoveryPoll::Pending,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(seq: u64, outcome: ExecOutcome, inc: u64) -> ExecutionStatusV2 {
        // SAFETY: all-zero is a valid status (numbers and text).
        let mut s: ExecutionStatusV2 = unsafe { core::mem::zeroed() };
        s.action_seq = seq;
        s.outcome = outcome as u32;
        s.header.incarnation = inc;
        s
    }

    #[test]
    fn each_outcome_leads_a_source_to_one_next_step() {
        assert_eq!(RecoveryPoll::Pending.then("t"), Then::Pending);
        assert_eq!(RecoveryPoll::Done(7).then("t"), Then::WaitSettled(Some(7)));
        assert_eq!(RecoveryPoll::Refused("link down".into()).then("t"), Then::WaitSettled(None));
        assert_eq!(RecoveryPoll::ServoRestarted.then("t"), Then::WaitSettled(None));
        assert_eq!(RecoveryPoll::GiveUp("no outcome".into()).then("t"), Then::Stop("no outcome".into()));
    }

    #[test]
    fn a_recovery_is_done_refused_given_up_or_lost_with_its_servo() {
        let r = Recovery { seq: 4, t_ns: 1_000, servo: 7 };
        let mut n = 0;
        assert_eq!(r.poll(Some(&status(4, ExecOutcome::InProgress, 7)), 2_000, 10_000, &mut n), RecoveryPoll::Pending);
        assert_eq!(r.poll(Some(&status(4, ExecOutcome::Done, 7)), 2_000, 10_000, &mut n), RecoveryPoll::Done(4));
        // Another servo's status about the same seq is not ours.
        assert_eq!(r.poll(Some(&status(4, ExecOutcome::Done, 8)), 2_000, 10_000, &mut n), RecoveryPoll::ServoRestarted);
        for _ in 1..MAX_REFUSALS {
            assert!(matches!(r.poll(Some(&status(4, ExecOutcome::Rejected, 7)), 2_000, 10_000, &mut n), RecoveryPoll::Refused(_)));
        }
        assert!(matches!(r.poll(Some(&status(4, ExecOutcome::Rejected, 7)), 2_000, 10_000, &mut n), RecoveryPoll::GiveUp(_)));
        let mut n = 0;
        assert!(matches!(r.poll(Some(&status(3, ExecOutcome::Done, 7)), 20_000, 10_000, &mut n), RecoveryPoll::GiveUp(_)));
    }
}
