//! `vlink`: the operator console's command line and its server. The commands live in `cli`;
//! this parses the command line, runs the command and turns a failure into a one-line message
//! and an exit code.

#![cfg_attr(test, allow(clippy::unwrap_used))]

mod bench;
mod bench_serve;
mod cli;
mod server;
mod wire;

use clap::Parser;
use cli::{output, Failure};
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = match cli::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
                return if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
                    ExitCode::from(2)
                } else {
                    ExitCode::SUCCESS
                };
            }
            let text = e.to_string();
            let first = text
                .lines()
                .next()
                .unwrap_or("invalid arguments")
                .trim_start_matches("error: ");
            output::error(&format!("{first} (see vlink --help)"));
            return ExitCode::from(2);
        }
    };
    match cli::run(cli.command) {
        // A reader that stopped reading has what it wanted.
        Ok(()) | Err(Failure::Closed) => ExitCode::SUCCESS,
        Err(Failure::Message(msg)) => {
            output::error(&msg);
            ExitCode::from(2)
        }
    }
}
