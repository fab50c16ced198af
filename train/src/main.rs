//! `mambatalk-train`: the training binary. Not built yet: it arrives with the training issue.
//! Until then the binary says so and exits with an error.

fn main() -> std::process::ExitCode {
    eprintln!("mambatalk-train is not implemented yet: training arrives with the training issue (see README)");
    std::process::ExitCode::FAILURE
}
