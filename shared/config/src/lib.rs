//! # wavecrab-config
//!
//! The stack's configuration file (`/etc/wavecrab/wavecrab.toml` when installed): a `[stack]`
//! table for what every service shares (`instance`, `scenario`) and a table per service
//! (`[coordinator]`, `[servo-bridge]`, `[contact-monitor]`, `[logger]`, `[telemetry]`) whose keys are that
//! service's command-line options without the leading `--` (`tick-hz = 500`,
//! `lockstep = true`). A service started with `--config FILE` reads its table and its
//! `[stack]` keys as if given first on its command line, so options given after them win.
//!
//! Every mistake is reported with the file, line and key, before anything starts: an
//! unknown table or key, a value of the wrong type, a value the option refuses.

#![warn(missing_docs)]

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use clap::error::{ContextKind, ContextValue, ErrorKind};
use clap::{CommandFactory, FromArgMatches};

/// The tables a configuration file may hold.
pub const TABLES: [&str; 6] = ["stack", "coordinator", "servo-bridge", "contact-monitor", "logger", "telemetry"];

pub use wavecrab_diag::ConfigError;

/// One option read from the file.
#[derive(Debug, Clone)]
struct Entry {
    table: String,
    key: String,
    /// Line and column of the key.
    at: (usize, usize),
    /// `--key` and its value (none for a flag).
    args: Vec<String>,
}

/// The keys of `[stack]`: options several services share, each given to every service that
/// has it (the bridge, the monitor and the coordinator all judge a foot loaded by the same
/// force threshold).
pub const STACK_KEYS: [&str; 3] = ["instance", "scenario", "force-threshold-n"];

/// Reads `file` for `service` (one of [`TABLES`], not `stack`), checking every table and
/// key against the service's options (`cmd`), and returns the arguments it stands for.
fn entries(file: &Path, src: &str, service: &str, cmd: &clap::Command) -> Result<Vec<Entry>, ConfigError> {
    let file_name = file.display().to_string();
    let err = |at: usize, key: &str, message: String| wavecrab_diag::at(src, &file_name, Some(at..at), key, message);
    let doc = toml::de::DeTable::parse(src)
        .map_err(|e| wavecrab_diag::at(src, &file_name, e.span(), "syntax", e.message().trim().to_owned()))?;
    let mut out = Vec::new();
    for (table, value) in doc.get_ref() {
        let t = table.get_ref().as_ref();
        let table_at = table.span().start;
        if !TABLES.contains(&t) {
            return Err(err(table_at, t, format!("unknown table (tables: {})", TABLES.join(", "))));
        }
        let Some(keys) = value.get_ref().as_table() else {
            return Err(err(table_at, t, "must be a table ([name] followed by key = value lines)".into()));
        };
        for (key, v) in keys {
            let k = key.get_ref().as_ref();
            let at = key.span().start;
            let name = format!("{t}.{k}");
            let arg = cmd.get_arguments().find(|a| a.get_long() == Some(k) && !["config", "check-config"].contains(&k));
            if t == "stack" {
                if !STACK_KEYS.contains(&k) {
                    return Err(err(at, &name, format!("unknown key ([stack] holds {})", STACK_KEYS.join(", "))));
                }
                if arg.is_none() {
                    continue; // a service without that option (the contact monitor has no scenario)
                }
            } else if t != service {
                continue;
            }
            let Some(arg) = arg else {
                let mut known: Vec<&str> = cmd
                    .get_arguments()
                    .filter_map(|a| a.get_long())
                    .filter(|l| !["config", "check-config", "help", "version"].contains(l))
                    .collect();
                known.sort();
                return Err(err(at, &name, format!("unknown key (keys of [{t}]: {})", known.join(", "))));
            };
            let is_flag = matches!(arg.get_action(), clap::ArgAction::SetTrue);
            let flag = format!("--{k}");
            let args = match v.get_ref() {
                toml::de::DeValue::Boolean(b) if is_flag => {
                    if *b {
                        vec![flag]
                    } else {
                        vec![]
                    }
                }
                _ if is_flag => return Err(err(at, &name, "must be true or false".into())),
                // `--key=value`, one argument: a value that starts with `-` (a negative
                // number) is never taken for an option.
                toml::de::DeValue::String(s) => vec![format!("{flag}={s}")],
                toml::de::DeValue::Integer(i) => {
                    let n = i64::from_str_radix(&i.as_str().replace('_', ""), i.radix())
                        .map_err(|e| err(at, &name, format!("not an integer: {e}")))?;
                    vec![format!("{flag}={n}")]
                }
                toml::de::DeValue::Float(x) => {
                    let f: f64 = x
                        .as_str()
                        .replace('_', "")
                        .parse()
                        .map_err(|e| err(at, &name, format!("not a number: {e}")))?;
                    vec![format!("{flag}={f}")]
                }
                other => {
                    return Err(err(at, &name, format!("must be a string or a number, not a {}", other.type_str())))
                }
            };
            out.push(Entry { table: t.to_owned(), key: k.to_owned(), at: wavecrab_diag::line_col(src, at), args });
        }
    }
    Ok(out)
}

/// Where each option taken from the configuration file came from: (`--flag`, `FILE:LINE:
/// table.key`), set by [`parse`]. Options given on the command line are not in it.
static ORIGINS: std::sync::OnceLock<Vec<(String, String)>> = std::sync::OnceLock::new();

/// Whether this run only checks its configuration (`--check-config`), set by [`parse`].
static CHECK_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Where the value of option `flag` (`--tick-hz`) came from, when it came from the
/// configuration file: `FILE:LINE: table.key`.
pub fn origin(flag: &str) -> Option<&'static str> {
    ORIGINS.get()?.iter().find(|(f, _)| f == flag).map(|(_, o)| o.as_str())
}

/// Whether the process was started with `--check-config`: it must run every check a start
/// runs, then exit 0 before it opens anything.
pub fn check_only() -> bool {
    CHECK_ONLY.load(std::sync::atomic::Ordering::Relaxed)
}

/// What a service should do with its command line.
#[derive(Debug)]
pub enum Parsed<A> {
    /// Run with these arguments.
    Run(A),
    /// Stop with this exit status (2 for a configuration error), the message already printed.
    Exit(i32),
}

/// Parses the command line of `service` (a table name of [`TABLES`]), merged with the file
/// named by `--config FILE` when there is one. A configuration error is printed as
/// `FILE:LINE: table.key: what` and ends with exit status 2; nothing is started.
/// With `--check-config` the arguments are returned too, and [`check_only`] says so: the
/// service runs the checks of a start (ranges, scenario, hardware) and exits before it
/// opens anything.
pub fn parse<A: CommandFactory + FromArgMatches>(service: &str) -> Parsed<A> {
    let argv: Vec<OsString> = std::env::args_os().collect();
    let check = argv.iter().any(|a| a == "--check-config");
    let argv: Vec<OsString> = argv.into_iter().filter(|a| a != "--check-config").collect();
    CHECK_ONLY.store(check, std::sync::atomic::Ordering::Relaxed);
    match parse_with_origins::<A>(service, argv) {
        Ok((a, origins)) => {
            let _ = ORIGINS.set(origins);
            Parsed::Run(a)
        }
        Err(Failure::Config(e)) => {
            eprintln!("{e}");
            Parsed::Exit(2)
        }
        Err(Failure::Cli(e)) => {
            let _ = e.print();
            Parsed::Exit(e.exit_code())
        }
    }
}

/// Why a command line was refused.
#[derive(Debug)]
pub enum Failure {
    /// A mistake in the configuration file.
    Config(ConfigError),
    /// A mistake on the command line itself (or `--help`, `--version`).
    Cli(clap::Error),
}

/// [`parse`] from given arguments (the first is the program name).
pub fn parse_from<A: CommandFactory + FromArgMatches>(
    service: &str,
    argv: impl IntoIterator<Item = impl Into<OsString>>,
) -> Result<A, Failure> {
    parse_with_origins(service, argv).map(|(a, _)| a)
}

/// [`parse_from`], with where each option taken from the file came from.
#[allow(clippy::type_complexity)]
fn parse_with_origins<A: CommandFactory + FromArgMatches>(
    service: &str,
    argv: impl IntoIterator<Item = impl Into<OsString>>,
) -> Result<(A, Vec<(String, String)>), Failure> {
    let argv: Vec<OsString> = argv.into_iter().map(Into::into).collect();
    let cmd = A::command()
        .args_override_self(true)
        .arg(
            clap::Arg::new("config")
                .long("config")
                .value_name("FILE")
                .value_parser(clap::value_parser!(PathBuf))
                .help("Stack configuration file (TOML): the [stack] table and this service's table"),
        )
        .arg(
            clap::Arg::new("check-config")
                .long("check-config")
                .action(clap::ArgAction::SetTrue)
                .help("Check the command line and the configuration file, then exit (0: valid)"),
        );
    // Find --config first (the file is read before the command line is checked).
    let mut file: Option<PathBuf> = None;
    for (i, a) in argv.iter().enumerate().skip(1) {
        let a = a.to_string_lossy();
        if a == "--" {
            break;
        } else if a == "--config" {
            file = argv.get(i + 1).map(PathBuf::from);
        } else if let Some(f) = a.strip_prefix("--config=") {
            file = Some(PathBuf::from(f));
        }
    }
    let Some(file) = file else {
        let m = cmd.try_get_matches_from(&argv).map_err(Failure::Cli)?;
        return Ok((A::from_arg_matches(&m).map_err(Failure::Cli)?, Vec::new()));
    };
    let src = std::fs::read_to_string(&file).map_err(|e| {
        Failure::Config(ConfigError {
            file: file.display().to_string(),
            line: 0,
            column: 0,
            key: "file".into(),
            message: format!("cannot read: {e}"),
        })
    })?;
    let mut entries = entries(&file, &src, service, &cmd).map_err(Failure::Config)?;
    // [stack] first, and a key of the service's own table replaces the same key of [stack].
    let own: Vec<String> = entries.iter().filter(|e| e.table != "stack").map(|e| e.key.clone()).collect();
    entries.retain(|e| e.table != "stack" || !own.contains(&e.key));
    entries.sort_by_key(|e| e.table != "stack");
    let mut merged: Vec<OsString> = vec![argv.first().cloned().unwrap_or_default()];
    for e in &entries {
        merged.extend(e.args.iter().map(OsString::from));
    }
    merged.extend(argv.iter().skip(1).cloned());
    let matches = cmd.try_get_matches_from(&merged).map_err(|e| {
        // A value the option refuses: name the key it came from, when it came from the file.
        let bad = match e.get(ContextKind::InvalidArg) {
            Some(ContextValue::String(s)) => s.split_whitespace().next().map(|f| f.trim_start_matches('-').to_owned()),
            _ => None,
        };
        match bad.and_then(|k| entries.iter().find(|x| x.key == k)) {
            Some(x) if matches!(e.kind(), ErrorKind::ValueValidation | ErrorKind::InvalidValue) => {
                let value = match e.get(ContextKind::InvalidValue) {
                    Some(ContextValue::String(v)) => format!(" `{v}`"),
                    _ => String::new(),
                };
                Failure::Config(ConfigError {
                    file: file.display().to_string(),
                    line: x.at.0,
                    column: x.at.1,
                    key: format!("{}.{}", x.table, x.key),
                    message: format!(
                        "invalid value{value}: {}",
                        e.to_string().lines().next().unwrap_or("").trim_start_matches("error: ")
                    ),
                })
            }
            _ => Failure::Cli(e),
        }
    })?;
    // The command line wins over the file: an option given on it did not come from the file.
    let given = |flag: &str| {
        argv.iter().skip(1).any(|a| {
            let a = a.to_string_lossy();
            a == flag || a.starts_with(&format!("{flag}="))
        })
    };
    let origins = entries
        .iter()
        .filter(|e| !given(&format!("--{}", e.key)))
        .map(|e| (format!("--{}", e.key), format!("{}:{}:{}: {}.{}", file.display(), e.at.0, e.at.1, e.table, e.key)))
        .collect();
    Ok((A::from_arg_matches(&matches).map_err(Failure::Cli)?, origins))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Svc {
        #[arg(long)]
        scenario: PathBuf,
        #[arg(long, default_value = "default")]
        instance: String,
        #[arg(long, default_value_t = 500.0)]
        tick_hz: f64,
        #[arg(long, default_value_t = 80)]
        priority: i32,
        #[arg(long)]
        lockstep: bool,
        #[arg(long)]
        force_threshold_n: Option<f64>,
    }

    #[derive(Parser, Debug)]
    struct Logger {
        #[arg(long, default_value = "default")]
        instance: String,
    }

    fn write(dir: &wavecrab_testkit::TempDir, name: &str, text: &str) -> PathBuf {
        wavecrab_testkit::write(dir.path(), name, text)
    }

    fn run(file: &Path, extra: &[&str]) -> Result<Svc, Failure> {
        let mut argv = vec!["svc".to_owned(), "--config".to_owned(), file.display().to_string()];
        argv.extend(extra.iter().map(|s| s.to_string()));
        parse_from::<Svc>("coordinator", argv)
    }

    fn config_error(r: Result<Svc, Failure>) -> ConfigError {
        match r {
            Err(Failure::Config(e)) => e,
            other => panic!("expected a configuration error, got {other:?}"),
        }
    }

    #[test]
    fn the_file_fills_the_options_and_the_command_line_wins() {
        let dir = wavecrab_testkit::scratch();
        let f = write(
            &dir,
            "good.toml",
            "[stack]\ninstance = \"robot\"\nscenario = \"/etc/wavecrab/terrain.toml\"\n\n[coordinator]\ntick-hz = 1_000\npriority = 90\nlockstep = false\n\n[servo-bridge]\nbusy-poll = true\n",
        );
        let a = run(&f, &[]).unwrap();
        assert_eq!(a.instance, "robot");
        assert_eq!(a.scenario, PathBuf::from("/etc/wavecrab/terrain.toml"));
        assert_eq!(a.tick_hz, 1000.0);
        assert_eq!(a.priority, 90);
        assert!(!a.lockstep);
        let a = run(&f, &["--tick-hz", "250", "--lockstep"]).unwrap();
        assert_eq!(a.tick_hz, 250.0);
        assert!(a.lockstep);
    }

    #[test]
    fn a_shared_stack_key_reaches_every_service_that_has_the_option() {
        let dir = wavecrab_testkit::scratch();
        let f = write(&dir, "shared.toml", "[stack]\nscenario = \"s.toml\"\nforce-threshold-n = 12.5\n");
        assert_eq!(run(&f, &[]).unwrap().force_threshold_n, Some(12.5));
        // A service's own table wins over [stack].
        let f = write(
            &dir,
            "own.toml",
            "[stack]\nscenario = \"s.toml\"\nforce-threshold-n = 12.5\n[coordinator]\nforce-threshold-n = 30\n",
        );
        assert_eq!(run(&f, &[]).unwrap().force_threshold_n, Some(30.0));
        // A service without the option (the logger) is not given it.
        let argv = ["logger".to_owned(), "--config".to_owned(), f.display().to_string()];
        assert_eq!(parse_from::<Logger>("logger", argv).unwrap().instance, "default");
        // Anything else in [stack] is named with the keys it holds.
        let f = write(&dir, "bad.toml", "[stack]\nscenario = \"s.toml\"\ntick-hz = 500\n");
        let e = config_error(run(&f, &[]));
        assert_eq!((e.line, e.key.as_str()), (3, "stack.tick-hz"));
        assert!(e.to_string().contains("instance, scenario, force-threshold-n"), "{e}");
    }

    #[test]
    fn a_negative_number_in_the_file_is_a_value_for_the_service_to_judge() {
        // Not taken for an option: the service's own range check names it (file, line, key).
        let dir = wavecrab_testkit::scratch();
        let f =
            write(&dir, "neg.toml", "[stack]\nscenario = \"s.toml\"\n[coordinator]\ntick-hz = -5.5\npriority = -1\n");
        let a = run(&f, &[]).unwrap();
        assert_eq!(a.tick_hz, -5.5);
        assert_eq!(a.priority, -1);
    }

    #[test]
    fn mistakes_name_file_line_and_key() {
        let dir = wavecrab_testkit::scratch();
        let e = config_error(run(
            &write(&dir, "k.toml", "[stack]\nscenario = \"s.toml\"\n[coordinator]\ntick-hz = 500\ntick_hz = 5\n"),
            &[],
        ));
        assert_eq!((e.line, e.key.as_str()), (5, "coordinator.tick_hz"));
        assert!(e.message.contains("unknown key") && e.message.contains("tick-hz"), "{e}");
        let e = config_error(run(&write(&dir, "t.toml", "[coordinater]\ntick-hz = 500\n"), &[]));
        assert_eq!((e.line, e.key.as_str()), (1, "coordinater"));
        let e = config_error(run(
            &write(&dir, "v.toml", "[stack]\nscenario = \"s\"\n[coordinator]\npriority = \"high\"\n"),
            &[],
        ));
        assert_eq!((e.line, e.key.as_str()), (4, "coordinator.priority"));
        assert!(e.message.contains("invalid value"), "{e}");
        let e =
            config_error(run(&write(&dir, "b.toml", "[stack]\nscenario = \"s\"\n[coordinator]\nlockstep = 1\n"), &[]));
        assert_eq!((e.line, e.key.as_str()), (4, "coordinator.lockstep"));
        let e = config_error(run(&write(&dir, "a.toml", "[stack]\nscenario = [1, 2]\n"), &[]));
        assert_eq!((e.line, e.key.as_str()), (2, "stack.scenario"));
        let e = config_error(run(&write(&dir, "s.toml", "[coordinator]\ntick-hz = = 5\n"), &[]));
        assert_eq!((e.line, e.key.as_str()), (2, "syntax"));
        let e = config_error(run(Path::new("/nonexistent/wavecrab.toml"), &[]));
        assert_eq!(e.key, "file");
        assert!(e.to_string().starts_with("/nonexistent/wavecrab.toml: file: cannot read"), "{e}");
    }
}
