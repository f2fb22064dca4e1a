//! Inference process: keypoint set (+ image) → action (`robohitch/policy/action`).
//!
//! Every keypoint set is answered with exactly one `ActionV1` carrying the observation's frame
//! seq, keypoint seq and capture time. Only `status = Valid` actions are executable; until a
//! trained model ships, the answer is `NoModel` (no fake actions). Stages: `input_age`, `total`,
//! `output_age`.

use hitch_bus::shutdown_requested;
use hitch_runtime::Context;
use rt_config::clock::monotonic_ns;
use shared_types::{services, ActionStatus, ActionV1, HealthState, KeypointSetV1};
use std::path::Path;
use std::time::Duration;

/// What the process can do with its configured model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicyState {
    /// No model file: every answer is `NoModel`.
    NoModel(String),
    /// A model file exists but cannot be run by this build.
    Unusable(String),
}

impl PolicyState {
    pub fn detect(model_path: &Path) -> PolicyState {
        if !model_path.is_file() {
            PolicyState::NoModel(format!("no model at {}", model_path.display()))
        } else {
            PolicyState::Unusable("policy runtime (ONNX) is not integrated yet".to_string())
        }
    }

    fn status(&self) -> ActionStatus {
        match self {
            PolicyState::NoModel(_) => ActionStatus::NoModel,
            PolicyState::Unusable(_) => ActionStatus::ModelError,
        }
    }

    fn health(&self) -> HealthState {
        match self {
            PolicyState::NoModel(_) => HealthState::NoModel,
            PolicyState::Unusable(_) => HealthState::Fault,
        }
    }

    fn detail(&self) -> &str {
        match self {
            PolicyState::NoModel(s) | PolicyState::Unusable(s) => s,
        }
    }
}

/// Fills the answer to one keypoint set (allocation-free).
pub fn answer(kp: &KeypointSetV1, policy: &PolicyState, now_ns: u64, max_age_ns: u64, out: &mut ActionV1) {
    out.header.t_capture_ns = kp.header.t_capture_ns;
    out.frame_seq = kp.frame_seq;
    out.keypoints_seq = kp.header.seq;
    let age = now_ns.saturating_sub(kp.header.t_capture_ns);
    if age > max_age_ns {
        out.status = ActionStatus::InvalidObservation as u32;
        out.detail.set("observation older than max_observation_age_ms");
        return;
    }
    out.status = policy.status() as u32;
    out.detail.set(policy.detail());
}

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    let keypoints = ctx.bus.subscriber::<KeypointSetV1>(services::KEYPOINTS)?;
    let mut publisher = ctx.bus.publisher::<ActionV1>(services::ACTION)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_in = ctx.hist.stage("input_age")?;
    let st_total = ctx.hist.stage("total")?;
    let st_out = ctx.hist.stage("output_age")?;
    let policy = PolicyState::detect(&ctx.config.inference.model_path);
    heartbeat.set(policy.health(), policy.detail());
    let max_age_ns = ctx.config.inference.max_observation_age_ms * 1_000_000;
    let wait = Duration::from_millis(ctx.config.run.heartbeat_period_ms);

    while !shutdown_requested() {
        keypoints.wait(wait)?;
        while let Some(kp) = keypoints.receive()? {
            let t_in = monotonic_ns();
            ctx.hist.record(st_in, t_in.saturating_sub(kp.header.t_capture_ns));
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = kp.header.seq;
            match publisher.publish(|out| answer(&kp, &policy, t_in, max_age_ns, out)) {
                Ok(_) => {
                    let t_out = monotonic_ns();
                    ctx.hist.record(st_total, t_out - t_in);
                    ctx.hist.record(st_out, t_out.saturating_sub(kp.header.t_capture_ns));
                    heartbeat.outputs_published += 1;
                }
                Err(_) => heartbeat.errors += 1,
            }
        }
        let now = monotonic_ns();
        let _ = heartbeat.tick(now);
        if flush.due(now) {
            ctx.hist.flush()?;
        }
    }
    heartbeat.set(HealthState::Stopping, "termination requested");
    let _ = heartbeat.send_now();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kp() -> KeypointSetV1 {
        // SAFETY: all-zero is a valid KeypointSetV1.
        let mut k: KeypointSetV1 = unsafe { core::mem::zeroed() };
        k.header.seq = 11;
        k.header.t_capture_ns = 1_000;
        k.frame_seq = 5;
        k
    }

    fn act(k: &KeypointSetV1, p: &PolicyState, now: u64) -> ActionV1 {
        // SAFETY: all-zero is a valid ActionV1.
        let mut a: ActionV1 = unsafe { core::mem::zeroed() };
        answer(k, p, now, 1_000_000, &mut a);
        a
    }

    #[test]
    fn without_a_model_every_answer_is_no_model_and_carries_the_observation() {
        let p = PolicyState::detect(Path::new("/nonexistent/model.onnx"));
        assert!(matches!(p, PolicyState::NoModel(_)));
        let a = act(&kp(), &p, 2_000);
        assert_eq!(a.status_code(), ActionStatus::NoModel);
        assert_eq!((a.frame_seq, a.keypoints_seq, a.header.t_capture_ns), (5, 11, 1_000));
        assert_eq!(a.done, 0);
    }

    #[test]
    fn stale_observation_is_never_valid() {
        let p = PolicyState::NoModel("x".into());
        let a = act(&kp(), &p, 1_000 + 2_000_000);
        assert_eq!(a.status_code(), ActionStatus::InvalidObservation);
    }

    #[test]
    fn a_model_file_this_build_cannot_run_is_a_model_error() {
        let dir = std::env::temp_dir().join(format!("rh-inf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("m.onnx");
        std::fs::write(&f, b"not really").unwrap();
        let p = PolicyState::detect(&f);
        assert_eq!(act(&kp(), &p, 2_000).status_code(), ActionStatus::ModelError);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
