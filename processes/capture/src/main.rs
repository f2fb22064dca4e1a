use shared_types::ProcessId;
use std::process::ExitCode;

fn main() -> ExitCode {
    hitch_runtime::main("capture", ProcessId::Capture, hitch_capture::run)
}
