//! What a benchmark ran on, reported beside its figures: the CPU's model, the cores, and the load
//! average when the run started and when it ended. On a shared 2-core machine a build or another
//! benchmark beside a run skews both sides' times and their ratio, and the same code's ratio to
//! PyTorch was 0.72-0.78 on one 2-core CPU model and 0.83-1.14 on another (`bench finetune`):
//! a figure without these cannot be compared with another.

/// The start of a benchmark run.
pub struct Machine {
    load_at_start: Option<[f64; 3]>,
}

impl Machine {
    pub fn start() -> Machine {
        Machine { load_at_start: load_average() }
    }

    /// `{"cpu", "cores", "load_average": {"start": [1, 5, 15 min], "end": [...]}}`, the end read
    /// now (`null` where the system does not say).
    pub fn record(&self) -> serde_json::Value {
        let cpu = gpcr::device::memory(&candle_core::Device::Cpu).map(|m| m.name);
        let cores = std::thread::available_parallelism().map(|n| n.get()).ok();
        serde_json::json!({
            "cpu": cpu, "cores": cores,
            "load_average": {"start": self.load_at_start, "end": load_average()},
        })
    }
}

/// The record of [`Machine::record`] as one line of a text report.
pub fn describe(record: &serde_json::Value) -> String {
    let load =
        |k: &str| record["load_average"][k][0].as_f64().map_or("unknown".to_string(), |l| format!("{l:.2}"));
    let cores = record["cores"].as_u64().map_or("? cores".to_string(), |n| format!("{n} cores"));
    format!(
        "machine: {}, {cores}; load average (1 min) {} at the start, {} at the end",
        record["cpu"].as_str().unwrap_or("unknown CPU"),
        load("start"),
        load("end")
    )
}

/// The 1, 5 and 15 minute load averages (Linux `/proc/loadavg`; `None` elsewhere).
fn load_average() -> Option<[f64; 3]> {
    let text = std::fs::read_to_string("/proc/loadavg").ok()?;
    let mut it = text.split_whitespace().map(|x| x.parse::<f64>().ok());
    Some([it.next()??, it.next()??, it.next()??])
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    #[test]
    fn the_record_names_this_cpu_and_two_load_readings() {
        let m = Machine::start();
        let r = m.record();
        assert!(r["cpu"].as_str().is_some_and(|c| !c.is_empty()), "{r}");
        assert!(r["cores"].as_u64().is_some_and(|n| n >= 1), "{r}");
        for k in ["start", "end"] {
            let l = r["load_average"][k].as_array().unwrap_or_else(|| panic!("{k}: {r}"));
            assert!(l.len() == 3 && l.iter().all(|x| x.as_f64().is_some_and(|x| x >= 0.0)), "{r}");
        }
        let line = describe(&r);
        assert!(
            line.starts_with("machine: ") && line.contains("cores") && !line.contains("unknown"),
            "{line}"
        );
    }
}
