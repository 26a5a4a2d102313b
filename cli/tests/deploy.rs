//! Deployment: the systemd units and the staged install (deploy/), checked offline with
//! systemd-analyze, and the services' refusal of bad configuration files.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{bin_dir, repo, tmp};

/// Exposure score (systemd-analyze security, ×10) every unit must stay at or below; the
/// README states it.
const SECURITY_THRESHOLD: u32 = 25;

const SERVICES: [&str; 5] = ["coordinator", "servo-bridge", "contact-monitor", "logger", "telemetry"];

fn install(root: &Path, extra: &[&str]) -> std::process::Output {
    Command::new("sh")
        .arg(repo().join("deploy/install.sh"))
        .arg("--root")
        .arg(root)
        .arg("--bin")
        .arg(bin_dir())
        .args(extra)
        .output()
        .unwrap()
}

fn staged(name: &str) -> PathBuf {
    let root = tmp(name);
    let _ = std::fs::remove_dir_all(&root);
    let out = install(&root, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    root
}

#[test]
fn a_staged_install_holds_the_binaries_units_and_config_and_uninstalls() {
    let root = staged("stage-install");
    for s in SERVICES {
        assert!(root.join(format!("usr/local/bin/wavecrab-{s}")).is_file(), "{s} binary");
        let unit = std::fs::read_to_string(root.join(format!("etc/systemd/system/wavecrab-{s}.service"))).unwrap();
        // The telemetry service is an observer: no real-time limits, and it may listen on TCP.
        let rt: &[&str] = if s == "telemetry" {
            &["RestrictRealtime=yes"]
        } else {
            &["LimitMEMLOCK=infinity", "LimitRTPRIO=", "RestrictAddressFamilies=AF_UNIX\n"]
        };
        for key in rt {
            assert!(unit.contains(key), "wavecrab-{s}.service has {key}");
        }
        for key in [
            "Type=notify",
            "WatchdogSec=",
            "Restart=on-failure",
            "User=wavecrab",
            "NoNewPrivileges=yes",
            "ProtectSystem=strict",
            "ProtectHome=yes",
            "--config /etc/wavecrab/wavecrab.toml",
        ] {
            assert!(unit.contains(key), "wavecrab-{s}.service has {key}");
        }
        // Shared memory must outlive each service.
        let settings: Vec<&str> = unit.lines().filter(|l| !l.starts_with('#')).collect();
        assert!(!settings.iter().any(|l| l.starts_with("RemoveIPC=yes") || l.starts_with("DynamicUser=yes")));
    }
    let coord = std::fs::read_to_string(root.join("etc/systemd/system/wavecrab-coordinator.service")).unwrap();
    assert!(coord.contains("Requires=wavecrab-servo-bridge.service"));
    assert!(coord.contains("After=wavecrab-servo-bridge.service"));
    for f in [
        "etc/systemd/system/wavecrab.target",
        "etc/wavecrab/wavecrab.toml",
        "etc/wavecrab/scenario.toml",
        "etc/iceoryx2/iceoryx2.toml",
        "usr/lib/tmpfiles.d/wavecrab.conf",
        "usr/lib/sysusers.d/wavecrab.conf",
    ] {
        assert!(root.join(f).is_file(), "{f}");
    }
    let ipc = std::fs::read_to_string(root.join("etc/iceoryx2/iceoryx2.toml")).unwrap();
    assert!(ipc.contains("root-path = \"/run/wavecrab/iceoryx2/\""));
    // An installed config is never overwritten.
    let conf = root.join("etc/wavecrab/wavecrab.toml");
    let mine = std::fs::read_to_string(&conf).unwrap().replace("tick-hz = 500", "tick-hz = 250");
    std::fs::write(&conf, &mine).unwrap();
    assert!(install(&root, &[]).status.success());
    assert_eq!(std::fs::read_to_string(&conf).unwrap(), mine);
    // Uninstall: binaries and units go, config stays.
    let out = install(&root, &["--uninstall"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for s in SERVICES {
        assert!(!root.join(format!("usr/local/bin/wavecrab-{s}")).exists());
        assert!(!root.join(format!("etc/systemd/system/wavecrab-{s}.service")).exists());
    }
    assert!(conf.is_file());
}

#[test]
fn an_install_with_a_bad_config_stops_and_names_file_line_and_key() {
    let root = tmp("stage-bad");
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(root.join("etc/wavecrab")).unwrap();
    let conf = root.join("etc/wavecrab/wavecrab.toml");
    std::fs::write(&conf, "[stack]\ninstance = \"robot\"\nscenario = \"/etc/wavecrab/scenario.toml\"\n[servo-bridge]\ndeadman-period = 50\n").unwrap();
    let out = install(&root, &[]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("{}:5:1: servo-bridge.deadman-period: unknown key", conf.display())), "{err}");
}

/// Every file under `root`, relative to it.
fn files_under(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut dirs = vec![root.to_owned()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_owned());
            }
        }
    }
    out.sort();
    out
}

#[test]
fn an_install_with_an_out_of_range_value_exits_2_naming_it_and_installs_nothing() {
    // Each service's own range check, as a start runs it (not only the file's keys).
    for (table, key, value, line) in [
        ("coordinator", "tick-hz", "0", 5),
        ("servo-bridge", "resume-tolerance-mm", "-1.0", 5),
        ("contact-monitor", "debounce", "0", 5),
        ("logger", "flush-ms", "0", 5),
    ] {
        let root = tmp(&format!("stage-range-{table}"));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(root.join("etc/wavecrab")).unwrap();
        let conf = root.join("etc/wavecrab/wavecrab.toml");
        let text = format!(
            "[stack]\ninstance = \"robot\"\nscenario = \"/etc/wavecrab/scenario.toml\"\n[{table}]\n{key} = {value}\n[logger]\nrecord = \"/var/lib/wavecrab/recordings/stack.mcap\"\n"
        );
        let text = if table == "logger" {
            format!("[stack]\ninstance = \"robot\"\nscenario = \"/etc/wavecrab/scenario.toml\"\n[logger]\n{key} = {value}\nrecord = \"/var/lib/wavecrab/recordings/stack.mcap\"\n")
        } else {
            text
        };
        std::fs::write(&conf, &text).unwrap();
        let out = install(&root, &[]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{table}.{key} = {value}: {err}");
        let at = format!("{}:{line}:1: {table}.{key}: --{key}", conf.display());
        assert!(err.contains(&at), "{table}.{key} = {value}: the error names {at}: {err}");
        assert!(err.contains("nothing was installed"), "{err}");
        assert_eq!(
            files_under(&root),
            vec![PathBuf::from("etc/wavecrab/wavecrab.toml")],
            "{table}.{key} = {value}: nothing installed"
        );
    }
}

/// systemd-analyze, run on the staged units against the staged root (which needs the
/// system's own units beside them, as an image has).
fn analyze(root: &Path, args: &[&str]) -> std::process::Output {
    let system = Path::new("/usr/lib/systemd/system");
    let dest = root.join("usr/lib/systemd/system");
    if !dest.exists() {
        std::fs::create_dir_all(&dest).unwrap();
        for e in std::fs::read_dir(system).unwrap().flatten() {
            let p = e.path();
            if p.is_file() && !p.is_symlink() {
                std::fs::copy(&p, dest.join(e.file_name())).unwrap();
            }
        }
    }
    Command::new("systemd-analyze")
        .arg(format!("--root={}", root.display()))
        .args(args)
        .current_dir(root.join("etc/systemd/system"))
        .output()
        .expect("systemd-analyze (systemd) is needed by the deployment tests")
}

#[test]
fn every_unit_verifies_cleanly_and_scores_within_the_security_threshold() {
    let root = staged("stage-analyze");
    let mut units: Vec<String> = SERVICES.iter().map(|s| format!("wavecrab-{s}.service")).collect();
    units.push("wavecrab.target".into());
    for u in &units {
        let out = analyze(&root, &["verify", "--man=no", u]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.trim().is_empty(), "systemd-analyze verify {u}:\n{err}");
        assert!(out.status.success(), "{u}");
    }
    for u in &units[..SERVICES.len()] {
        let out = analyze(&root, &["security", "--offline=yes", &format!("--threshold={SECURITY_THRESHOLD}"), u]);
        let text = String::from_utf8_lossy(&out.stdout);
        let score: f64 = text
            .lines()
            .find(|l| l.contains("Overall exposure level"))
            .and_then(|l| l.split(':').nth(1))
            .and_then(|r| r.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no score for {u}: {text}"));
        assert!(score * 10.0 <= SECURITY_THRESHOLD as f64 && out.status.success(), "{u}: exposure {score}");
    }
}

#[test]
fn a_service_refuses_a_bad_config_before_it_starts() {
    let dir = tmp("bad-configs");
    std::fs::create_dir_all(&dir).unwrap();
    let cases: [(&str, &str, &str); 4] = [
        ("malformed.toml", "[coordinator]\ntick-hz = = 500\n", ":2:11: syntax:"),
        ("wrong-type.toml", "[coordinator]\ntick-hz = \"fast\"\n", ":2:1: coordinator.tick-hz: invalid value `fast`"),
        ("unknown.toml", "[coordinator]\ntickhz = 500\n", ":2:1: coordinator.tickhz: unknown key"),
        ("truncated.toml", "[coordinator]\ntick-hz = 5", ""),
    ];
    let exe = bin_dir().join("wavecrab-coordinator");
    for (name, text, expect) in cases {
        let f = dir.join(name);
        let text = if name == "truncated.toml" { "[coordinator\n" } else { text };
        std::fs::write(&f, text).unwrap();
        let out = Command::new(&exe)
            .args(["--scenario", "/nonexistent.toml", "--instance", "bad-config", "--config"])
            .arg(&f)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        assert!(err.lines().count() == 1, "{name}: one message: {err}");
        assert!(err.starts_with(&f.display().to_string()), "{name}: {err}");
        assert!(err.contains(expect), "{name}: {err}");
        // Nothing started: no node of that instance.
        assert!(wavecrab_messages::ipc::nodes_of("bad-config").is_empty());
    }
}

#[test]
fn a_service_refuses_a_bad_scenario_before_it_starts() {
    let dir = tmp("bad-scenarios");
    std::fs::create_dir_all(&dir).unwrap();
    let cases: [(&str, &str, &str); 4] = [
        ("malformed.toml", "[gait]\nlegs = = 4\n", ":2:"),
        ("truncated.toml", "[gait]\nlegs = 4\n[terrain\n", ":3:"),
        ("wrong-type.toml", "[gait]\nlegs = \"four\"\n", ":2:"),
        ("out-of-range.toml", "[gait]\nlegs = 5\n", ":2:8: gait.legs"),
    ];
    for service in ["coordinator", "servo-bridge"] {
        let exe = bin_dir().join(format!("wavecrab-{service}"));
        for (name, text, expect) in cases {
            let f = dir.join(name);
            std::fs::write(&f, text).unwrap();
            let out = Command::new(&exe).args(["--instance", "bad-scenario", "--scenario"]).arg(&f).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{service} {name}: {err}");
            assert!(err.starts_with(&format!("{}{expect}", f.display())), "{service} {name}: {err}");
            assert!(wavecrab_messages::ipc::nodes_of("bad-scenario").is_empty());
        }
    }
}
