//! `mambatalk-train`: trains the `stream` model on a BEAT2-layout dataset. See
//! `mambatalk-train --help` and the library docs ([`mambatalk_train`]).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    let args = mambatalk_train::Args::parse();
    let summary = mambatalk_train::run(&args)?;
    println!("{summary}");
    Ok(())
}
