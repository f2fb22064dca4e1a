use shared_types::ProcessId;
use std::process::ExitCode;

fn main() -> ExitCode {
    hitch_runtime::main("inference", ProcessId::Inference, hitch_inference::run)
}
