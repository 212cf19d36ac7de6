//! `microhand status` and `microhand cmd`, run from another terminal or program.

use anyhow::{Context, bail};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{ProcessStatus, SafetySample, UserCommand, command, mode};
use microhand_types::time::{monotonic_ns, realtime_ns};
use std::time::Duration;

/// The roles of a configuration's processes.
pub fn roles(cfg: &Config) -> Vec<String> {
    microhand_runtime::Role::all(cfg)
        .into_iter()
        .map(|r| r.name().to_string())
        .collect()
}

/// Prints one line per process: alive or dead, cycles, age of its last output.
pub fn status(cfg: &Config, out: &mut dyn std::io::Write) -> anyhow::Result<bool> {
    let prefix = &cfg.pipeline.service_prefix;
    let nodes = ipc::list_nodes(prefix);
    let node = ipc::node(prefix, &format!("status-{}", std::process::id()))?;
    let now = monotonic_ns();
    writeln!(
        out,
        "{:<12} {:<6} {:>8} {:>10} {:>12} {:>8}",
        "process", "state", "pid", "cycles", "last output", "errors"
    )?;
    let mut all_alive = true;
    for role in roles(cfg) {
        let name = format!("{prefix}.{role}");
        let alive = nodes.iter().find(|(n, _)| *n == name).map(|(_, a)| *a);
        let spec = ipc::TopicSpec {
            name: "status",
            max_publishers: 1,
            max_subscribers: 4,
            history: 1,
            buffer: 2,
        };
        let inlet =
            Inlet::<ProcessStatus>::open(&node, prefix, &spec, Some(&ipc::status_name(&role)))?;
        let mut st = None;
        for _ in 0..20 {
            if let Ok((Some(s), _)) = inlet.latest() {
                st = Some(s);
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let state = match alive {
            Some(true) => "alive",
            Some(false) => "dead",
            None => "absent",
        };
        all_alive &= alive == Some(true);
        match st {
            Some(s) => writeln!(
                out,
                "{role:<12} {state:<6} {:>8} {:>10} {:>10.1}ms {:>8}",
                s.pid,
                s.cycles,
                now.saturating_sub(s.t_last_output_ns) as f64 / 1e6,
                s.errors
            )?,
            None => writeln!(
                out,
                "{role:<12} {state:<6} {:>8} {:>10} {:>12} {:>8}",
                "-", "-", "-", "-"
            )?,
        }
    }
    Ok(all_alive)
}

/// A parsed operator command.
pub fn parse_command(words: &[String]) -> anyhow::Result<(u32, f64)> {
    let w: Vec<&str> = words.iter().map(String::as_str).collect();
    Ok(match w.as_slice() {
        ["estop"] => (command::ESTOP, 0.0),
        ["reset"] => (command::RESET, 0.0),
        ["clutch", "on"] => (command::CLUTCH, 1.0),
        ["clutch", "off"] => (command::CLUTCH, 0.0),
        ["scale", k] => {
            let v: f64 = k
                .parse()
                .with_context(|| format!("scale {k:?} is not a number"))?;
            if !v.is_finite() || v <= 0.0 {
                bail!("scale must be a finite number > 0");
            }
            (command::SCALE, v)
        }
        ["mode", "teleop"] => (command::MODE, f64::from(mode::TELEOP)),
        ["mode", "hold"] => (command::MODE, f64::from(mode::HOLD)),
        _ => bail!("commands: estop | reset | clutch on|off | scale K | mode teleop|hold"),
    })
}

/// Sends an operator command to the watchdog and reports the safety state that follows.
pub fn cmd(
    cfg: &Config,
    words: &[String],
    source: u32,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<bool> {
    let (kind, value) = parse_command(words)?;
    if kind == command::SCALE {
        let r = cfg.teleop.motion_scale_range;
        if value < r[0] || value > r[1] {
            bail!("scale {value} is outside teleop.motion_scale_range {r:?}");
        }
        microhand_teleop::stability::check_motion_scale(&cfg.stability, value)
            .map_err(|e| anyhow::anyhow!("scale {value} refused: {e}"))?;
    }
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, &format!("cmd-{}", std::process::id()))?;
    let outlet = Outlet::<UserCommand>::open(&node, prefix, &ipc::COMMAND, None)?;
    let safety = Inlet::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let c = UserCommand {
        seq: realtime_ns(),
        t_ns: monotonic_ns(),
        value,
        kind,
        source,
    };
    outlet.send(c)?;
    // Wait for the watchdog's next states to show the effect.
    let deadline = monotonic_ns() + 1_000_000_000;
    let mut last = None;
    while monotonic_ns() < deadline {
        if let Ok((Some(s), _)) = safety.latest() {
            if s.t_ns > c.t_ns + 2_000_000 {
                last = Some(s);
                break;
            }
            last = Some(s);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    match last {
        None => {
            writeln!(
                out,
                "no watchdog answered on prefix {prefix:?}: is the pipeline running?"
            )?;
            Ok(false)
        }
        Some(s) => {
            let reasons: Vec<&str> = microhand_watchdog::reason_names(s.reason).collect();
            writeln!(
                out,
                "sent {}; watchdog: motion_permitted={} estop_latched={} reasons={:?} mode={} console_clutch={} scale={} generation={}",
                words.join(" "),
                s.motion_permitted,
                s.estop_latched,
                reasons,
                if s.mode == mode::HOLD {
                    "hold"
                } else {
                    "teleop"
                },
                s.console_clutch,
                s.motion_scale,
                s.generation
            )?;
            Ok(true)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    #[test]
    fn commands_parse_and_bad_ones_are_refused() {
        assert_eq!(parse_command(&w("estop")).unwrap(), (command::ESTOP, 0.0));
        assert_eq!(
            parse_command(&w("clutch on")).unwrap(),
            (command::CLUTCH, 1.0)
        );
        assert_eq!(
            parse_command(&w("scale 0.3")).unwrap(),
            (command::SCALE, 0.3)
        );
        assert_eq!(
            parse_command(&w("mode hold")).unwrap(),
            (command::MODE, f64::from(mode::HOLD))
        );
        for bad in [
            "",
            "estop now",
            "clutch maybe",
            "scale x",
            "scale NaN",
            "scale -1",
            "scale inf",
            "mode fast",
            "jump",
        ] {
            assert!(parse_command(&w(bad)).is_err(), "{bad:?} accepted");
        }
    }
}
