//! `mambatalk-train`: trains the `stream` model on a BEAT2-layout dataset, evaluates a
//! checkpoint on held-out data (`mambatalk-train eval`) and exports it as the server's model
//! file (`mambatalk-train export`). See `mambatalk-train --help`,
//! `mambatalk-train eval --help` and the library docs ([`mambatalk_train`]).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if argv.get(1).is_some_and(|a| a == "eval") {
        let args = mambatalk_train::EvalArgs::parse_from(
            std::iter::once(argv[0].clone()).chain(argv[2..].iter().cloned()),
        );
        let report = mambatalk_train::run_eval(&args)?;
        println!("{}", report.markdown());
        return Ok(());
    }
    if argv.get(1).is_some_and(|a| a == "figures") {
        let args = mambatalk_train::figures::FiguresArgs::parse_from(
            std::iter::once(argv[0].clone()).chain(argv[2..].iter().cloned()),
        );
        for c in mambatalk_train::figures::run_figures(&args)? {
            println!("{}", serde_json::to_string(&c)?);
        }
        return Ok(());
    }
    if argv.get(1).is_some_and(|a| a == "export") {
        let args = mambatalk_train::ExportArgs::parse_from(
            std::iter::once(argv[0].clone()).chain(argv[2..].iter().cloned()),
        );
        let bytes = mambatalk_train::export(&args)?;
        println!(
            "wrote {} ({:.1} MB) and its config",
            args.to.display(),
            bytes as f64 / 1e6
        );
        return Ok(());
    }
    let args = mambatalk_train::Args::parse();
    let summary = mambatalk_train::run(&args)?;
    println!("{summary}");
    Ok(())
}
