use shared_types::ProcessId;
use std::process::ExitCode;

fn main() -> ExitCode {
    hitch_runtime::main("servo", ProcessId::Servo, hitch_servo::run)
}
