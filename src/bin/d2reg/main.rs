//! The `d2reg` command line: `info`, `register`, `demo`, `funnel`.

mod demo;
mod funnel;
mod info;
mod register;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// GPU-accelerated registration of point clouds in the squared distance field.
#[derive(Parser)]
#[command(name = "d2reg", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a point cloud file's format, point count, fields, bounds and spacing.
    Info(info::InfoArgs),
    /// Register SOURCE to TARGET and print T_target_source.
    Register(register::RegisterArgs),
    /// Register a built-in partial, noisy scan of a curved surface with each metric (no files).
    Demo(demo::DemoArgs),
    /// Convergence funnel: register from a grid or random set of starts around a known truth.
    Funnel(funnel::FunnelArgs),
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => info::run(&args),
        Command::Register(args) => register::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Funnel(args) => funnel::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
