//! What a latency figure depends on, read off the machine: CPU, cores, kernel, preemption
//! model, clock source, frequency governor. Fields that cannot be read are `None`.

use serde::Serialize;

/// The machine a run or a benchmark ran on.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct Fingerprint {
    /// Host name.
    pub hostname: Option<String>,
    /// CPU model (first `model name` of /proc/cpuinfo).
    pub cpu_model: Option<String>,
    /// Online CPUs of the machine.
    pub cores: usize,
    /// Kernel release (`uname -r`).
    pub kernel: Option<String>,
    /// Kernel version string (`uname -v`): carries `PREEMPT`, `PREEMPT_RT`, `PREEMPT_DYNAMIC`.
    pub kernel_version: Option<String>,
    /// Preemption model: `PREEMPT_RT`, `PREEMPT`, `PREEMPT_DYNAMIC` (with the active mode
    /// where /sys/kernel/debug says so) or `none`.
    pub preemption: String,
    /// Current clock source.
    pub clocksource: Option<String>,
    /// CPU frequency governor of cpu0.
    pub governor: Option<String>,
}

fn read(path: &str) -> Option<String> {
    std::fs::read_to_string(path).ok().map(|s| s.trim().to_owned()).filter(|s| !s.is_empty())
}

fn uname() -> (Option<String>, Option<String>, Option<String>) {
    // SAFETY: utsname is plain old data; uname() fills it and returns 0 on success.
    let mut u: libc::utsname = unsafe { core::mem::zeroed() };
    // SAFETY: `u` is a valid, writable utsname.
    if unsafe { libc::uname(&mut u) } != 0 {
        return (None, None, None);
    }
    let field = |f: &[libc::c_char]| -> Option<String> {
        let bytes: Vec<u8> = f.iter().take_while(|c| **c != 0).map(|c| *c as u8).collect();
        String::from_utf8(bytes).ok().filter(|s| !s.is_empty())
    };
    (field(&u.nodename), field(&u.release), field(&u.version))
}

/// Reads the fingerprint of this machine.
pub fn fingerprint() -> Fingerprint {
    let (hostname, kernel, kernel_version) = uname();
    let cpu_model = read("/proc/cpuinfo").and_then(|s| {
        s.lines()
            .find(|l| l.starts_with("model name") || l.starts_with("Model"))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_owned())
    });
    let v = kernel_version.clone().unwrap_or_default();
    let mut preemption = if v.contains("PREEMPT_RT") {
        "PREEMPT_RT".to_owned()
    } else if v.contains("PREEMPT_DYNAMIC") {
        "PREEMPT_DYNAMIC".to_owned()
    } else if v.contains("PREEMPT") {
        "PREEMPT".to_owned()
    } else {
        "none".to_owned()
    };
    if let Some(mode) = read("/sys/kernel/debug/sched/preempt") {
        // The active mode is the one in parentheses.
        if let Some(active) = mode.split_whitespace().find(|w| w.starts_with('(')) {
            preemption.push_str(&format!(" {active}"));
        }
    } else if let Some(mode) = read("/proc/cmdline").as_deref().and_then(boot_preempt) {
        // Without debugfs, a dynamic kernel's mode is the boot parameter's, when one is given
        // (`preempt=none` leaves a task in a system call unpreempted until it returns: a
        // latency tail no priority removes).
        preemption.push_str(&format!(" (preempt={mode})"));
    }
    Fingerprint {
        hostname,
        cpu_model,
        // Online CPUs of the machine (not of this thread's affinity mask).
        // SAFETY: sysconf has no preconditions.
        cores: (unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }).max(1) as usize,
        kernel,
        kernel_version,
        preemption,
        clocksource: read("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        governor: read("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor"),
    }
}

/// The `preempt=` parameter of a kernel command line (the words before `--`, which go to init).
fn boot_preempt(cmdline: &str) -> Option<&str> {
    cmdline.split_whitespace().take_while(|w| *w != "--").find_map(|w| w.strip_prefix("preempt="))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_boot_preemption_mode_is_the_kernels_parameter_not_inits() {
        assert_eq!(super::boot_preempt("quiet preempt=none panic=1 -- preempt=full"), Some("none"));
        assert_eq!(super::boot_preempt("quiet -- preempt=full"), None);
        assert_eq!(super::boot_preempt("root=/dev/sda1 preempt=voluntary\n"), Some("voluntary"));
    }

    #[test]
    fn reads_this_machine() {
        let f = super::fingerprint();
        assert!(f.cores >= 1);
        assert!(f.kernel.is_some(), "uname works on Linux");
    }
}
