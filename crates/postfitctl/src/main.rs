//! `postfitctl`: the operators' command line for `postfitd` (the reference is
//! `postfitctl --help` and the `postfitctl` library docs).

fn main() -> std::process::ExitCode {
    postfitctl::main(std::env::args_os())
}
