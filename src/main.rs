//! The `trackfuse` binary: parse the command line, run the subcommand, map
//! its outcome to the exit code (0 ok, 1 runtime failure, 2 bad input).

fn main() {
    std::process::exit(trackfuse::cli::main());
}
