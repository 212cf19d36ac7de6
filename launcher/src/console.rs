//! `microhand status` and `microhand cmd`, run from another terminal or program. The process
//! table is [`crate::hmi::procs`]'s, shared with the console.

use anyhow::{Context, bail};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Outlet, Reader};
use microhand_types::sample::{CommandAck, SafetySample, UserCommand, command, mode, orientation};
use microhand_types::time::{monotonic_ns, realtime_ns};
use std::time::Duration;

/// The roles of a configuration's processes.
pub fn roles(cfg: &Config) -> Vec<String> {
    microhand_runtime::Role::all(cfg)
        .into_iter()
        .map(|r| r.name().to_string())
        .collect()
}

/// Prints one line per process: alive, stopped, stalled, dead or absent, cycles, age of its last
/// output, errors, CPU use. Returns whether every process is alive.
pub fn status(cfg: &Config, out: &mut dyn std::io::Write) -> anyhow::Result<bool> {
    crate::hmi::procs::status(cfg, false, out)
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
        ["mode", "camera"] => (command::MODE, f64::from(mode::CAMERA)),
        ["grip", k] => {
            let v: f64 = k
                .parse()
                .with_context(|| format!("grip {k:?} is not a number"))?;
            if !v.is_finite() || v <= 0.0 {
                bail!("grip amplitude must be a finite number > 0");
            }
            (command::GRIP_AMPLITUDE, v)
        }
        ["tremor", "off"] => (command::TREMOR_CUTOFF, 0.0),
        ["tremor", hz] => {
            let v: f64 = hz
                .parse()
                .with_context(|| format!("tremor {hz:?} is not a number of Hz"))?;
            if !v.is_finite() || v < 0.0 {
                bail!("tremor cutoff must be a finite number of Hz >= 0 (or `off`)");
            }
            (command::TREMOR_CUTOFF, v)
        }
        ["orientation", "absolute"] => (command::ORIENTATION, f64::from(orientation::ABSOLUTE)),
        ["orientation", "relative"] => (command::ORIENTATION, f64::from(orientation::RELATIVE)),
        _ => bail!(
            "commands: estop | reset | clutch on|off | scale K | mode teleop|hold|camera | grip K | \
             tremor HZ|off | orientation absolute|relative"
        ),
    })
}

/// Sends an operator command to the watchdog and prints its acknowledgement (`accepted: ...`
/// or `refused: <reason>`) and the safety state that follows. Returns whether it was accepted
/// (false also when no watchdog answered). The watchdog alone decides: range and stability
/// checks are its (the same rules for every console).
pub fn cmd(
    cfg: &Config,
    words: &[String],
    source: u32,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<bool> {
    let (kind, value) = parse_command(words)?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, &format!("cmd-{}", std::process::id()))?;
    // Subscribed before sending: the acknowledgement topic keeps no history.
    let acks = Reader::<CommandAck>::open(&node, prefix, &ipc::COMMAND_ACK, None)?;
    let safety = Reader::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let outlet = Outlet::<UserCommand>::open(&node, prefix, &ipc::COMMAND, None)?;
    let c = UserCommand {
        seq: realtime_ns(),
        t_ns: monotonic_ns(),
        value,
        kind,
        source,
    };
    // No wake-up: the watchdog polls its commands every tick.
    outlet.publish(c)?;
    let deadline = monotonic_ns() + 1_000_000_000;
    let mut ack = None;
    while ack.is_none() && monotonic_ns() < deadline {
        while let Ok(Some(a)) = acks.receive() {
            if a.source == c.source && a.seq == c.seq && a.kind == c.kind {
                ack = Some(a);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let Some(ack) = ack else {
        writeln!(
            out,
            "no watchdog answered on prefix {prefix:?}: is the pipeline running?"
        )?;
        return Ok(false);
    };
    let text = microhand_watchdog::ack_text(ack.reason);
    if ack.accepted == 1 {
        writeln!(out, "accepted: {text}")?;
    } else {
        writeln!(out, "refused: {text}")?;
    }
    // The watchdog's state after it handled the command (its next samples).
    let deadline = monotonic_ns() + 200_000_000;
    let mut last = None;
    while monotonic_ns() < deadline {
        if let Ok((Some(s), _)) = safety.latest() {
            last = Some(s);
            if s.t_ns >= ack.t_ns {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    if let Some(s) = last {
        let reasons: Vec<&str> = microhand_watchdog::reason_names(s.reason).collect();
        writeln!(
            out,
            "sent {}; watchdog: motion_permitted={} estop_latched={} reasons={:?} mode={} console_clutch={} scale={} generation={}",
            words.join(" "),
            s.motion_permitted,
            s.estop_latched,
            reasons,
            mode::name(s.mode),
            s.console_clutch,
            s.motion_scale,
            s.generation
        )?;
    }
    Ok(ack.accepted == 1)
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
        assert_eq!(
            parse_command(&w("grip 1.5")).unwrap(),
            (command::GRIP_AMPLITUDE, 1.5)
        );
        assert_eq!(
            parse_command(&w("tremor off")).unwrap(),
            (command::TREMOR_CUTOFF, 0.0)
        );
        assert_eq!(
            parse_command(&w("tremor 6")).unwrap(),
            (command::TREMOR_CUTOFF, 6.0)
        );
        assert_eq!(
            parse_command(&w("orientation absolute")).unwrap(),
            (command::ORIENTATION, f64::from(orientation::ABSOLUTE))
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
            "grip 0",
            "grip NaN",
            "tremor -1",
            "tremor slow",
            "orientation sideways",
        ] {
            assert!(parse_command(&w(bad)).is_err(), "{bad:?} accepted");
        }
    }
}
