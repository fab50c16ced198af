//! `mambatalk-server`: the websocket + HTTP service. Not built yet: it arrives with the
//! server issue (protocol v1, HTTP batch, limits, metrics). Until then the binary says so and
//! exits with an error instead of pretending to serve.

fn main() -> std::process::ExitCode {
    eprintln!("mambatalk-server is not implemented yet: the streaming server arrives with the server issue (see README)");
    std::process::ExitCode::FAILURE
}
