//! `postfitctl`: the operators' command line for `postfitd` (the reference is
//! `postfitctl --help` and the `postfit::ctl` module docs).

fn main() -> std::process::ExitCode {
    postfit::ctl::main(std::env::args_os())
}
