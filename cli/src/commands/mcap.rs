//! `ptpdata mcap info|records FILE`: look inside MCAP recordings before mapping them to episodes.

use std::path::PathBuf;

use ptpdata_ingest::mcap_read;

use crate::util::{human_bytes, print_json, ByteBar};

/// `ptpdata mcap …`.
#[derive(clap::Subcommand, Debug)]
pub enum McapCommand {
    /// Channels (topic, encoding, schema), message counts, time span and rates of a recording.
    ///
    /// Example: ptpdata mcap info robot.mcap
    Info {
        /// The MCAP file.
        file: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Decoded messages as JSON lines (`{"topic", "log_time", "message"}`): the field paths a
    /// mapping file names. ROS 2 (cdr + ros2msg) channels.
    ///
    /// Example: ptpdata mcap cat robot.mcap --topic /joint_states --limit 3
    Cat {
        /// The MCAP file.
        file: PathBuf,
        /// Only these topics (repeatable; default all).
        #[arg(long)]
        topic: Vec<String>,
        /// Stop after this many messages.
        #[arg(long)]
        limit: Option<usize>,
    },
    /// The file's record stream as JSON (chunks unpacked, message indexes left out), in the form
    /// of the MCAP conformance suite.
    ///
    /// Example: ptpdata mcap records robot.mcap | head
    Records {
        /// The MCAP file.
        file: PathBuf,
    },
}

impl McapCommand {
    pub fn run(&self) -> anyhow::Result<i32> {
        match self {
            McapCommand::Info { file, json } => {
                let i = {
                    let bar = ByteBar::new(false, "scan");
                    mcap_read::info_with_progress(file, &bar)?
                };
                if *json {
                    print_json(&i)?;
                    return Ok(0);
                }
                let span = i.log_time.map(|(a, b)| (b - a) as f64 * 1e-9);
                println!(
                    "{}: {}, profile {:?}, library {:?}; read from the {}",
                    i.file.display(),
                    human_bytes(i.bytes),
                    i.profile,
                    i.library,
                    if i.read_from == "summary" {
                        "summary section"
                    } else {
                        "records (no usable summary section)"
                    }
                );
                println!(
                    "{} messages over {}; {} chunks ({}); {} attachments, {} metadata",
                    i.messages,
                    span.map(|s| format!("{s:.3} s"))
                        .unwrap_or_else(|| "no time".into()),
                    i.chunks,
                    if i.compressions.is_empty() {
                        "-".to_string()
                    } else {
                        i.compressions
                            .iter()
                            .map(|c| if c.is_empty() { "none" } else { c.as_str() })
                            .collect::<Vec<_>>()
                            .join(", ")
                    },
                    i.attachments,
                    i.metadata
                );
                println!(
                    "{:>4}  {:<32} {:<10} {:<36} {:>9} {:>9}",
                    "id", "topic", "encoding", "schema", "messages", "rate Hz"
                );
                for c in &i.channels {
                    println!(
                        "{:>4}  {:<32} {:<10} {:<36} {:>9} {:>9}",
                        c.id,
                        c.topic,
                        c.message_encoding,
                        match (&c.schema, &c.schema_encoding) {
                            (Some(s), Some(e)) => format!("{s} ({e})"),
                            _ => "-".into(),
                        },
                        c.messages,
                        c.rate_hz
                            .map(|r| format!("{r:.2}"))
                            .unwrap_or_else(|| "-".into())
                    );
                }
                Ok(0)
            }
            McapCommand::Cat { file, topic, limit } => {
                use std::io::Write;
                let mapped = mcap_read::McapFile::open(file)?;
                let mut out = std::io::BufWriter::new(std::io::stdout().lock());
                let (mut n, mut werr) = (0usize, None);
                mcap_read::for_each_message_in(&mapped, topic, &mut |_, _| true, &mut |m| {
                    let line = serde_json::json!({
                        "topic": m.topic,
                        "log_time": m.log_time,
                        "publish_time": m.publish_time,
                        "message": m.value.to_json(),
                    });
                    if let Err(e) = writeln!(out, "{line}") {
                        werr = Some(e);
                        return false;
                    }
                    n += 1;
                    limit.is_none_or(|l| n < l)
                })?;
                if let Some(e) = werr {
                    return Err(e.into());
                }
                out.flush()?;
                Ok(0)
            }
            McapCommand::Records { file } => {
                let mapped = mcap_read::McapFile::open(file)?;
                let r = mcap_read::record_stream(file, mapped.bytes())?;
                print_json(&serde_json::json!({ "records": r }))?;
                Ok(0)
            }
        }
    }
}
