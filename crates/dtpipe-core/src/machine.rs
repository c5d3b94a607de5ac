//! Which machine ran a stage, so that a timing (a results table's wall time, a training's
//! samples per second, an evaluation's env steps per second) names its CPU.
//!
//! A cloud VM's "model name" is often only the vendor's family ("AMD EPYC"), which hides the
//! generation that sets training speed (and, through the kernels libtorch picks, the last bits
//! of a float): the description adds the CPU's family, model and stepping and the CPUs this
//! process may use.

use std::collections::BTreeSet;
use std::sync::OnceLock;

/// What a wall time recorded by a dtpipe before machines were recorded is marked with.
pub const NOT_RECORDED: &str = "not recorded";

/// The machines of a wall time: those recorded, else, for seconds measured before machines
/// were recorded (`timed`), [`NOT_RECORDED`]; none for no seconds.
pub fn of_timing(recorded: Option<&BTreeSet<String>>, timed: bool) -> BTreeSet<String> {
    match recorded {
        Some(m) => m.clone(),
        None if timed => BTreeSet::from([NOT_RECORDED.to_string()]),
        None => BTreeSet::new(),
    }
}

/// This machine, e.g. `AMD EPYC (AuthenticAMD family 26 model 2 stepping 1), 2 CPUs`.
pub fn this_machine() -> &'static str {
    static HERE: OnceLock<String> = OnceLock::new();
    HERE.get_or_init(|| {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        match std::fs::read_to_string("/proc/cpuinfo") {
            Ok(text) => describe(&text, cpus),
            Err(_) => format!("{} CPU, {cpus} CPUs", std::env::consts::ARCH),
        }
    })
}

/// The description of the first processor in `/proc/cpuinfo` text, with `cpus` usable CPUs.
pub fn describe(cpuinfo: &str, cpus: usize) -> String {
    let first = cpuinfo.split("\n\n").next().unwrap_or("");
    let field = |key: &str| {
        first.lines().find_map(|line| {
            let (k, v) = line.split_once(':')?;
            (k.trim() == key).then(|| v.trim().to_string())
        })
    };
    let name = field("model name").unwrap_or_else(|| format!("{} CPU", std::env::consts::ARCH));
    let id: Vec<String> = [
        field("vendor_id"),
        field("cpu family").map(|f| format!("family {f}")),
        field("model").map(|m| format!("model {m}")),
        field("stepping").map(|s| format!("stepping {s}")),
    ]
    .into_iter()
    .flatten()
    .collect();
    let plural = if cpus == 1 { "" } else { "s" };
    if id.is_empty() {
        format!("{name}, {cpus} CPU{plural}")
    } else {
        format!("{name} ({}), {cpus} CPU{plural}", id.join(" "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPYC: &str = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\n\
        model\t\t: 2\nmodel name\t: AMD EPYC\nstepping\t: 1\nflags\t\t: fpu avx512f\n\n\
        processor\t: 1\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 17\n\
        model name\t: AMD EPYC 9654\nstepping\t: 1\n";

    #[test]
    fn names_the_generation_a_bare_model_name_hides() {
        assert_eq!(
            describe(EPYC, 2),
            "AMD EPYC (AuthenticAMD family 26 model 2 stepping 1), 2 CPUs"
        );
    }

    #[test]
    fn a_cpuinfo_without_the_fields_still_describes_something() {
        let arm = "processor\t: 0\nBogoMIPS\t: 50.00\nCPU implementer\t: 0x41\n";
        assert_eq!(
            describe(arm, 1),
            format!("{} CPU, 1 CPU", std::env::consts::ARCH)
        );
        assert!(!this_machine().is_empty());
    }
}
