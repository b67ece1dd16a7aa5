//! The `vlink` command line: `args` is what clap parses, `parse` checks the values it leaves as
//! text, one module per family of commands runs them, and `output` prints every result.

mod args;
mod bench;
mod bench_vision;
mod failure;
mod kinematics;
pub(crate) mod output;
mod parse;
mod recover;
mod serve;
mod vision;

pub(crate) use args::Cli;
use args::Command;
pub(crate) use failure::Failure;

/// Runs one command.
pub(crate) fn run(command: Command) -> Result<(), Failure> {
    match command {
        Command::Fk(cmd) => kinematics::fk(cmd),
        Command::Ik(cmd) => kinematics::ik(cmd),
        Command::Plan(cmd) => kinematics::plan(cmd),
        Command::Sweep(cmd) => kinematics::sweep(cmd),
        Command::Urdf { arm } => kinematics::urdf(arm),
        Command::Demo => kinematics::demo(),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Serve(cmd) => serve::serve(*cmd),
        Command::User { action } => serve::user(action),
        Command::Detect(cmd) => vision::detect(cmd),
        Command::Calibrate(cmd) => vision::calibrate(cmd),
        Command::Recover(cmd) => recover::recover(cmd),
        Command::Export(cmd) => vision::export(cmd),
        Command::Simulate(cmd) => vision::simulate(cmd),
    }
}
