//! Capture process: puts RGB-D frames on `robohitch/camera/rgbd`.
//!
//! Sources (`[capture] source`):
//! - `replay`: plays a recording (docs/recording-format.md) at `rate_hz` from an absolute-deadline
//!   timer; each frame is stamped with the replay's own capture time (its time of validity on
//!   this bus), the recorded time goes to `t_device_ns`.
//! - `sim`: forwards frames rendered by the simulated cell (`robohitch/sim/camera/rgbd`), keeping
//!   their capture time, so perception runs exactly the code it runs on a real cell.
//! - `realsense`: needs librealsense, which this build does not link; it says so and exits.
//!
//! Stages recorded: `period_error` (replay timer lateness), `publish` (fill + send), `age_at_publish`
//! (t_publish − t_capture), `forward` (sim source copy).

pub mod recording;
pub mod synthetic;

use anyhow::Context as _;
use hitch_bus::shutdown_requested;
use hitch_runtime::Context;
use rt_config::clock::monotonic_ns;
use rt_config::timer::{PeriodicTimer, TimerError};
use rt_config::CaptureSource;
use shared_types::{services, FrameMeta, HealthState, RgbdFrameV2};
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum CaptureError {
    #[error("capture source {0} is not available in this build: {1}")]
    SourceUnavailable(&'static str, &'static str),
    #[error("source = \"replay\" needs [capture.replay]")]
    NoReplayConfig,
}

pub fn run(ctx: &mut Context) -> anyhow::Result<()> {
    match ctx.config.capture.source {
        CaptureSource::Replay => run_replay(ctx),
        CaptureSource::Sim => run_sim(ctx),
        CaptureSource::Realsense => Err(CaptureError::SourceUnavailable(
            "realsense",
            "librealsense is not linked; use source = \"replay\" or \"sim\"",
        )
        .into()),
    }
}

fn run_replay(ctx: &mut Context) -> anyhow::Result<()> {
    let replay = ctx.config.capture.replay.clone().ok_or(CaptureError::NoReplayConfig)?;
    let (manifest, frames) = recording::load(&replay.path)
        .with_context(|| format!("loading recording {}", replay.path.display()))?;
    let metas: Vec<FrameMeta> = frames.iter().map(|f| f.meta(&manifest)).collect();

    let mut publisher = ctx.bus.publisher::<RgbdFrameV2>(services::CAMERA_RGBD)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_period = ctx.hist.stage("period_error")?;
    let st_publish = ctx.hist.stage("publish")?;
    let st_age = ctx.hist.stage("age_at_publish")?;

    heartbeat.set(HealthState::Ok, &format!("replay {} frames", frames.len()));
    let period_ns = (1e9 / replay.rate_hz) as u64;
    let mut timer = PeriodicTimer::new(period_ns)?;
    let mut next = 0usize;
    let mut finished = false;

    while !shutdown_requested() {
        let tick = match timer.wait() {
            Ok(t) => t,
            Err(TimerError::Interrupted) => continue,
            Err(e) => return Err(e.into()),
        };
        ctx.hist.record(st_period, tick.late_ns);
        if !finished {
            let frame = &frames[next];
            let mut meta = metas[next];
            meta.t_device_ns = frame.entry.t_capture_ns;
            meta.t_capture_ns = tick.woke_ns;
            let t0 = monotonic_ns();
            // SAFETY: write_into initialises every field or returns an error before writing;
            // buffer sizes were checked when the recording was loaded.
            let mut write_result = Ok(());
            let sent = unsafe {
                publisher.publish_uninit(|dst| {
                    write_result = RgbdFrameV2::write_into(dst, &meta, &frame.rgb, &frame.depth);
                })
            };
            write_result.context("recorded frame has the wrong size")?;
            match sent {
                Ok(_) => {
                    let t1 = monotonic_ns();
                    ctx.hist.record(st_publish, t1 - t0);
                    ctx.hist.record(st_age, t1.saturating_sub(meta.t_capture_ns));
                    heartbeat.outputs_published += 1;
                }
                Err(_) => heartbeat.errors += 1,
            }
            next += 1;
            if next == frames.len() {
                if replay.loop_playback {
                    next = 0;
                } else {
                    finished = true;
                    heartbeat.set(HealthState::Ok, "replay finished");
                }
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

fn run_sim(ctx: &mut Context) -> anyhow::Result<()> {
    let input = ctx.bus.subscriber::<RgbdFrameV2>(services::SIM_CAMERA_RGBD)?;
    let mut publisher = ctx.bus.publisher::<RgbdFrameV2>(services::CAMERA_RGBD)?;
    let mut heartbeat = ctx.heartbeat()?;
    let mut flush = ctx.flush_schedule();
    let st_forward = ctx.hist.stage("forward")?;
    let st_age = ctx.hist.stage("age_at_publish")?;
    heartbeat.set(HealthState::Starting, "waiting for simulated camera frames");
    let wait = Duration::from_millis(ctx.config.run.heartbeat_period_ms);

    while !shutdown_requested() {
        input.wait(wait)?;
        while let Some(frame) = input.receive()? {
            heartbeat.inputs_received += 1;
            heartbeat.last_input_seq = frame.header.seq;
            let t0 = monotonic_ns();
            let meta = frame.meta();
            let mut write_result = Ok(());
            // SAFETY: write_into initialises every field (sizes are fixed by the type).
            let sent = unsafe {
                publisher.publish_uninit(|dst| {
                    write_result = RgbdFrameV2::write_into(dst, &meta, &frame.rgb, &frame.depth);
                })
            };
            write_result.context("frame size")?;
            if sent.is_ok() {
                let t1 = monotonic_ns();
                ctx.hist.record(st_forward, t1 - t0);
                ctx.hist.record(st_age, t1.saturating_sub(meta.t_capture_ns));
                heartbeat.outputs_published += 1;
                heartbeat.set(HealthState::Ok, "forwarding simulated camera");
            } else {
                heartbeat.errors += 1;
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
