use shared_types::ProcessId;
use std::process::ExitCode;

fn main() -> ExitCode {
    hitch_runtime::main("expert", ProcessId::Expert, hitch_expert::run)
}
