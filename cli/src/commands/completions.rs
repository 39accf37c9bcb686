//! `ptpdata completions SHELL` and `ptpdata man`: the command line's own description — every
//! subcommand, option and enum value clap knows — as a shell completion script (clap_complete) and
//! as manual pages (clap_mangen), so that packagers and users need nothing hand-written that could
//! drift from `--help`.

use std::path::PathBuf;

use anyhow::Context;

/// Arguments of `ptpdata completions`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The shell.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

impl Args {
    pub fn run(&self, mut cmd: clap::Command) -> anyhow::Result<i32> {
        // into a buffer first: clap_complete panics on a failed write (`| head`), while a plain
        // write error here reaches main, which treats a closed pipe as success
        let mut buf = Vec::new();
        clap_complete::generate(self.shell, &mut cmd, "ptpdata", &mut buf);
        use std::io::Write;
        std::io::stdout().write_all(&buf)?;
        Ok(0)
    }
}

/// Arguments of `ptpdata man`.
#[derive(clap::Args, Debug)]
pub struct ManArgs {
    /// Directory for `ptpdata.1` and `ptpdata-SUBCOMMAND[-…].1` (created if missing); without
    /// it the top-level page goes to standard output.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl ManArgs {
    pub fn run(&self, cmd: clap::Command) -> anyhow::Result<i32> {
        let Some(dir) = &self.out else {
            let mut buf = Vec::new();
            clap_mangen::Man::new(cmd).render(&mut buf)?;
            use std::io::Write;
            std::io::stdout().write_all(&buf)?;
            return Ok(0);
        };
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let mut written = 0;
        write_pages(&cmd.clone(), "ptpdata", dir, &mut written)?;
        eprintln!("wrote {written} manual pages into {}", dir.display());
        Ok(0)
    }
}

fn write_pages(
    cmd: &clap::Command,
    name: &str,
    dir: &std::path::Path,
    written: &mut usize,
) -> anyhow::Result<()> {
    if cmd.is_hide_set() {
        return Ok(());
    }
    // clap (built without its `string` feature) names commands with `&'static str`; a few short
    // names leaked once by a command that then exits cost nothing.
    let leaked: &'static str = Box::leak(name.to_string().into_boxed_str());
    let page = cmd.clone().name(leaked);
    let path = dir.join(format!("{name}.1"));
    let mut buf = Vec::new();
    clap_mangen::Man::new(page).render(&mut buf)?;
    std::fs::write(&path, buf).with_context(|| format!("cannot write {}", path.display()))?;
    *written += 1;
    for sub in cmd.get_subcommands() {
        if sub.get_name() != "help" {
            write_pages(sub, &format!("{name}-{}", sub.get_name()), dir, written)?;
        }
    }
    Ok(())
}
