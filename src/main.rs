//! The `idp3` command-line tool (the commands are in `cli/`).

mod cli;

fn main() -> anyhow::Result<()> {
    cli::main()
}
