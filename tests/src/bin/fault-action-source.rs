//! Fault-injection node: a command source that publishes heartbeats (as the expert) every 50 ms
//! and, after 0.3 s, one valid pick–place action; then keeps beating until killed. Tests kill it
//! mid-action to check that the servo stops the arm. SIGUSR1 publishes the same action again
//! (its original capture time: a stale observation), as a source replaying old data would.
//!
//! With `--recover` the one action is a recovery request instead (`ActionKind::Recover`: the
//! servo, holding off the observation pose after a stop, goes back to it).
//!
//! usage: fault-action-source --config F (--pick X,Y,Z --place X,Y,Z [--theta-rad T] | --recover)

use hitch_bus::Bus;
use rt_config::clock::monotonic_ns;
use shared_types::{services, ActionStatus, ActionV2, HealthState, HeartbeatV3, ProcessId};

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

static REPEAT: AtomicBool = AtomicBool::new(false);

extern "C" fn on_usr1(_: libc::c_int) {
    REPEAT.store(true, Ordering::SeqCst);
}

fn xyz(s: &str) -> [f32; 3] {
    let v: Vec<f32> = s.split(',').filter_map(|p| p.trim().parse().ok()).collect();
    [v[0], v[1], v[2]]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let get = |k: &str| args.iter().position(|a| a == k).and_then(|i| args.get(i + 1)).cloned();
    let cfg = rt_config::Config::load(std::path::Path::new(&get("--config").expect("--config"))).expect("config");
    let recover = args.iter().any(|a| a == "--recover");
    let pick = if recover { [0.0; 3] } else { xyz(&get("--pick").expect("--pick")) };
    let place = if recover { [0.0; 3] } else { xyz(&get("--place").expect("--place")) };
    let theta: f32 = get("--theta-rad").and_then(|s| s.parse().ok()).unwrap_or(0.0);
    let bus = Bus::open(&cfg.bus, &format!("fault-source-{}", std::process::id()), ProcessId::Expert).expect("bus");
    let mut hb = bus.publisher::<HeartbeatV3>(services::HEARTBEAT).expect("heartbeat");
    let mut act = bus.publisher::<ActionV2>(services::ACTION).expect("action");
    // Exactly once across restarts: number actions after the last one the servo handled.
    let status = bus.subscriber::<shared_types::ExecutionStatusV2>(services::EXEC_STATUS).expect("status");
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        let mut seen = None;
        while let Ok(Some(s)) = status.receive() {
            seen = Some(s.action_seq.max(s.last_completed_action_seq));
        }
        if let Some(seq) = seen {
            act.resume_after(seq);
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: the handler only stores to an atomic (async-signal-safe).
    unsafe { libc::signal(libc::SIGUSR1, on_usr1 as extern "C" fn(libc::c_int) as libc::sighandler_t) };
    let mut beats = 0u64;
    let mut t_action_ns = 0u64;
    loop {
        let _ = hb.publish(|m| {
            m.header.t_capture_ns = monotonic_ns();
            m.pid = std::process::id();
            m.state = HealthState::Ok as u32;
        });
        beats += 1;
        if beats == 6 {
            t_action_ns = monotonic_ns();
        }
        if beats == 6 || (t_action_ns != 0 && REPEAT.swap(false, Ordering::SeqCst)) {
            let _ = act.publish(|a| {
                if recover {
                    a.set_recover(t_action_ns);
                    return;
                }
                a.kind = shared_types::ActionKind::PickPlace as u32;
                a.header.t_capture_ns = t_action_ns;
                a.frame_seq = 1;
                a.keypoints_seq = 1;
                a.status = ActionStatus::Valid as u32;
                a.pick_position_base_m = pick;
                a.place_position_base_m = place;
                a.rotation_theta_rad = theta;
                a.detail.set("fault-injection source");
            });
        }
        std::thread::sleep(Duration::from_millis(50));
        if hitch_bus::shutdown_requested() {
            break;
        }
    }
}
