//! The `d2reg` command line: `info`, `register`, `demo`.

mod info;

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
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => info::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
