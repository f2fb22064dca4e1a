use shared_types::ProcessId;
use std::process::ExitCode;

fn main() -> ExitCode {
    hitch_runtime::main("perception", ProcessId::Perception, hitch_perception::run)
}
