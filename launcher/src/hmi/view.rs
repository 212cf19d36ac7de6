//! Drawing: the model on a terminal frame, laid out for the frame's size (80x24 shows the
//! essentials of every panel; larger frames add the sparkline, the drives and more log lines).
//! Pure: a frame, the model and the console's UI state in; nothing else read.

use super::keys::Page;
use super::model::{Level, Model, state_name};
use super::procs::{ProcState, ProcessRow};
use super::score::{HistoryEntry, Phase, Score};
use microhand_types::config::OrientationMode;
use microhand_types::sample::{DRIVES, flags, mode, stage};
use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Paragraph, Row, Sparkline, Table, Tabs};

/// What the view shows besides the model.
#[derive(Debug, Clone, Default)]
pub struct Ui {
    /// The page shown.
    pub page: Option<Page>,
    /// Log lines scrolled back from the newest (0 = follow).
    pub log_scroll: usize,
    /// The training task's name, when training.
    pub task: Option<String>,
    /// The history file.
    pub history_path: Option<String>,
    /// The best earlier attempt at this task.
    pub best: Option<HistoryEntry>,
    /// Stability verdicts of motion scales: (Kp, stable, text).
    pub verdicts: Vec<(f64, bool, String)>,
    /// Largest stable motion scale.
    pub max_stable_scale: f64,
    /// Service prefix.
    pub prefix: String,
    /// Monotonic now, ns.
    pub now_ns: u64,
    /// Wall-clock now, ns since the epoch.
    pub now_wall_ns: u64,
}

/// `HH:MM:SS.mmm` (UTC) of a wall-clock time.
pub fn clock(t_wall_ns: u64) -> String {
    let ms = t_wall_ns / 1_000_000;
    let s = ms / 1000;
    format!(
        "{:02}:{:02}:{:02}.{:03}",
        (s / 3600) % 24,
        (s / 60) % 60,
        s % 60,
        ms % 1000
    )
}

fn level_style(l: Level) -> Style {
    match l {
        Level::Info => Style::default(),
        Level::Warn => Style::default().fg(Color::Yellow),
        Level::Error => Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
    }
}

fn state_style(s: ProcState) -> Style {
    match s {
        ProcState::Alive => Style::default().fg(Color::Green),
        ProcState::Stalled | ProcState::Absent => Style::default().fg(Color::Yellow),
        ProcState::Stopped | ProcState::Dead => {
            Style::default().fg(Color::Red).add_modifier(Modifier::BOLD)
        }
    }
}

/// Draws the whole screen.
pub fn draw(f: &mut Frame, m: &Model, ui: &Ui) {
    let area = f.area();
    let [head, banner, body, foot] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(1),
        Constraint::Min(0),
        Constraint::Length(1),
    ])
    .areas(area);
    let page = ui.page.unwrap_or(Page::Overview);
    let titles: Vec<&str> = Page::ALL.iter().map(|p| p.title()).collect();
    let sel = Page::ALL.iter().position(|p| *p == page).unwrap_or(0);
    let narrow = area.width < 100;
    let t = clock(ui.now_wall_ns);
    // The clock first: the prefix is what gets cut when the line is short.
    let title_text = if narrow {
        format!("MicroHand {}", t.get(..8).unwrap_or(&t))
    } else {
        format!("MicroHand console {t} UTC {}", ui.prefix)
    };
    let tabs_w = 58u16;
    let title_w = (title_text.chars().count() as u16 + 1).min(area.width.saturating_sub(tabs_w));
    let [title, tabs] =
        Layout::horizontal([Constraint::Length(title_w), Constraint::Min(0)]).areas(head);
    f.render_widget(
        Paragraph::new(Span::styled(
            title_text,
            Style::default().add_modifier(Modifier::BOLD),
        )),
        title,
    );
    f.render_widget(
        Tabs::new(titles)
            .select(sel)
            .highlight_style(Style::default().add_modifier(Modifier::REVERSED))
            .divider("|"),
        tabs,
    );
    draw_banner(f, banner, m);
    match page {
        Page::Overview => draw_overview(f, body, m, ui),
        Page::Drives => draw_drives(f, body, m),
        Page::Parameters => draw_parameters(f, body, m, ui),
        Page::Training => draw_training(f, body, m, ui),
        Page::Log => draw_log(f, body, m, ui, true),
    }
    let keys = if narrow {
        "SPACE/e E-STOP r reset c clutch +/- Kp h/t/v hold/teleop/camera o,g/G,[/] params Tab q"
    } else {
        "SPACE/e E-STOP  r reset  c clutch  +/- scale  h hold  t teleop  v camera  o orient  g/G grip  [/]/\\ tremor  s/x train  Tab/1-5 page  q quit"
    };
    f.render_widget(
        Paragraph::new(keys).style(Style::default().add_modifier(Modifier::REVERSED)),
        foot,
    );
}

fn draw_banner(f: &mut Frame, area: Rect, m: &Model) {
    let (text, style) = match m.safety {
        None => (
            "NO WATCHDOG: no safety state received (is the pipeline running?)".to_string(),
            Style::default().fg(Color::Black).bg(Color::Yellow),
        ),
        Some((s, _)) => {
            let reasons: Vec<&str> = microhand_watchdog::reason_names(s.reason).collect();
            let gen_ = format!("gen {}", s.generation);
            if s.estop_latched == 1 {
                (
                    format!(
                        "E-STOP LATCHED: {} -- press r to reset ({gen_})",
                        reasons.join(", ")
                    ),
                    Style::default()
                        .fg(Color::White)
                        .bg(Color::Red)
                        .add_modifier(Modifier::BOLD),
                )
            } else if s.motion_permitted == 1 {
                let mut extra = String::new();
                if s.console_clutch == 1 {
                    extra.push_str(", console clutch held");
                }
                if s.holds > 0 {
                    extra.push_str(&format!(", {} holds", s.holds));
                }
                if let Some(pct) =
                    crate::availability::pct(s.engaged_permitted_cycles, s.engaged_cycles)
                {
                    extra.push_str(&format!(", availability {pct:.2} %"));
                }
                if s.mode == mode::CAMERA {
                    (
                        format!(
                            "CAMERA CONTROL: instruments held, the hands move the endoscope -- t to leave ({gen_}{extra})"
                        ),
                        Style::default().fg(Color::Black).bg(Color::Cyan),
                    )
                } else {
                    (
                        format!("MOTION PERMITTED ({gen_}{extra})"),
                        Style::default().fg(Color::Black).bg(Color::Green),
                    )
                }
            } else if s.hold == 1 {
                (
                    format!(
                        "HOLD (not latched): {} -- drives halted, resumes by itself ({gen_}, hold {})",
                        reasons.join(", "),
                        s.holds
                    ),
                    Style::default().fg(Color::Black).bg(Color::Yellow),
                )
            } else {
                let mut why = reasons.join(", ");
                if s.mode == mode::HOLD {
                    why = if why.is_empty() {
                        "mode hold".into()
                    } else {
                        format!("{why}, mode hold")
                    };
                }
                if why.is_empty() {
                    why = "drives re-enabling".into();
                }
                (
                    format!("MOTION NOT PERMITTED: {why} ({gen_})"),
                    Style::default().fg(Color::Black).bg(Color::Yellow),
                )
            }
        }
    };
    let mut line = vec![Span::styled(text, style)];
    if let Some(a) = m.last_ack {
        let word = if a.accepted == 1 {
            "accepted"
        } else {
            "REFUSED"
        };
        line.push(Span::styled(
            format!(
                "  last command: {} {word}: {}",
                super::model::describe_command(a.kind, a.value),
                microhand_watchdog::ack_text(a.reason)
            ),
            if a.accepted == 1 {
                Style::default()
            } else {
                Style::default()
                    .fg(Color::Yellow)
                    .add_modifier(Modifier::BOLD)
            },
        ));
    }
    if let Some(e) = &m.send_error {
        line.push(Span::styled(format!("  {e}"), level_style(Level::Error)));
    }
    f.render_widget(Paragraph::new(Line::from(line)), area);
}

fn draw_overview(f: &mut Frame, area: Rect, m: &Model, ui: &Ui) {
    let wide = area.width >= 150;
    let (main, side) = if wide {
        let [a, b] = Layout::horizontal([Constraint::Min(0), Constraint::Length(64)]).areas(area);
        (a, Some(b))
    } else {
        (area, None)
    };
    // Processes: one line each when there is height for it, else the drive simulators share one.
    let tall = main.height >= 44;
    let rows = process_lines(m, !tall);
    let proc_h = rows.len().max(1) as u16 + 2;
    let arm_h = 10u16;
    let rest = main.height.saturating_sub(proc_h + arm_h);
    let [top, arms, bottom] = Layout::vertical([
        Constraint::Length(proc_h),
        Constraint::Length(arm_h),
        Constraint::Length(rest),
    ])
    .areas(main);
    if main.width >= 110 {
        let [p, w] = Layout::horizontal([Constraint::Min(0), Constraint::Length(44)]).areas(top);
        draw_processes(f, p, rows);
        draw_watchdog(f, w, m);
    } else {
        draw_processes(f, top, rows);
    }
    let [l, r] =
        Layout::horizontal([Constraint::Percentage(50), Constraint::Percentage(50)]).areas(arms);
    draw_arm(f, l, m, ui, 0);
    draw_arm(f, r, m, ui, 1);
    if rest >= 7 {
        let [lat, log] =
            Layout::vertical([Constraint::Length(5), Constraint::Min(0)]).areas(bottom);
        draw_latency(f, lat, m, ui);
        draw_log(f, log, m, ui, false);
    } else if rest > 0 {
        let [lat, log] =
            Layout::vertical([Constraint::Length(1), Constraint::Min(0)]).areas(bottom);
        f.render_widget(Paragraph::new(latency_line(m)), lat);
        draw_log_lines(f, log, m, 0);
    }
    if let Some(side) = side {
        let [d, b] = Layout::vertical([Constraint::Length(18), Constraint::Min(0)]).areas(side);
        draw_drive_table(f, d, m, true);
        draw_buses(f, b, m);
    }
}

fn process_line(
    role: &str,
    state: ProcState,
    cycles: Option<u64>,
    age_ms: Option<f64>,
    errors: Option<u64>,
    cpu: Option<f64>,
) -> Line<'static> {
    let age = age_ms
        .map(|a| {
            if a < 1000.0 {
                format!("{a:.0}ms")
            } else {
                format!("{:.1}s", a / 1e3)
            }
        })
        .unwrap_or_else(|| "-".into());
    let dash = || "-".to_string();
    Line::from(vec![
        Span::raw(format!("{role:<14}")),
        Span::styled(format!("{:<8}", state.word()), state_style(state)),
        Span::raw(format!(
            "{:>10} {:>7} {:>5} {:>5}",
            cycles.map(|c| c.to_string()).unwrap_or_else(dash),
            age,
            errors.map(|e| e.to_string()).unwrap_or_else(dash),
            cpu.map(|c| format!("{c:.0}%")).unwrap_or_else(dash),
        )),
    ])
}

/// The process lines; with `group`, the drive simulators in one line when they all share a
/// state (their figures: the largest cycles, age, errors and CPU).
fn process_lines(m: &Model, group: bool) -> Vec<Line<'static>> {
    let sims: Vec<_> = m
        .processes
        .iter()
        .filter(|r| r.role.starts_with("drive-sim-"))
        .collect();
    let same = sims.windows(2).all(|w| w[0].state == w[1].state);
    let mut out = Vec::new();
    let mut sims_done = false;
    for r in &m.processes {
        if group && same && !sims.is_empty() && r.role.starts_with("drive-sim-") {
            if !sims_done {
                sims_done = true;
                let max_f = |f: &dyn Fn(&ProcessRow) -> Option<f64>| {
                    sims.iter().filter_map(|r| f(r)).reduce(f64::max)
                };
                out.push(process_line(
                    &format!("drive-sim x{}", sims.len()),
                    sims[0].state,
                    sims.iter().filter_map(|r| r.cycles).max(),
                    max_f(&|r| r.output_age_ms),
                    sims.iter().filter_map(|r| r.errors).max(),
                    max_f(&|r| r.cpu_percent),
                ));
            }
            continue;
        }
        out.push(process_line(
            &r.role,
            r.state,
            r.cycles,
            r.output_age_ms,
            r.errors,
            r.cpu_percent,
        ));
    }
    out
}

fn draw_processes(f: &mut Frame, area: Rect, lines: Vec<Line<'static>>) {
    f.render_widget(
        Paragraph::new(lines)
            .block(Block::bordered().title(" Processes: state, cycles, output age, errors, CPU ")),
        area,
    );
}

fn draw_watchdog(f: &mut Frame, area: Rect, m: &Model) {
    let mut lines = Vec::new();
    match m.safety {
        None => lines.push(Line::raw("no safety state")),
        Some((s, _)) => {
            let yes = |b: u8| if b == 1 { "yes" } else { "no" };
            lines.push(Line::raw(format!(
                "permitted {}  latched {}  gen {}",
                yes(s.motion_permitted),
                yes(s.estop_latched),
                s.generation
            )));
            let reasons: Vec<&str> = microhand_watchdog::reason_names(s.reason).collect();
            lines.push(Line::raw(format!(
                "reasons: {}",
                if reasons.is_empty() {
                    "-".into()
                } else {
                    reasons.join(", ")
                }
            )));
            lines.push(Line::raw(format!(
                "mode {}  clutch {}  Kp asked {}",
                mode::name(s.mode),
                if s.console_clutch == 1 { "on" } else { "off" },
                if s.motion_scale > 0.0 {
                    format!("{:.2}", s.motion_scale)
                } else {
                    "-".into()
                }
            )));
            if s.scale_cap > 0.0 {
                // Two hosts: the patient side caps the scale for the link's measured delays.
                lines.push(Line::raw(format!(
                    "Kp cap {:.3}: the largest stable for the link's measured delay",
                    s.scale_cap
                )));
            }
        }
    }
    lines.push(Line::styled(
        "consoles (seen since start):",
        Style::default().add_modifier(Modifier::DIM),
    ));
    for (src, r) in m.consoles.iter().take(6) {
        let me = if *src == m.source { "*" } else { " " };
        let b = |v: Option<bool>, on: &str, off: &str| match v {
            Some(true) => on.to_string(),
            Some(false) => off.to_string(),
            None => "-".into(),
        };
        lines.push(Line::raw(format!(
            "{me}{src:<8} clutch {} {} Kp {}",
            b(r.clutch, "on ", "off"),
            b(r.hold, "hold  ", "teleop"),
            r.scale
                .map(|k| format!("{k:.2}"))
                .unwrap_or_else(|| "-".into())
        )));
    }
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" Watchdog ")),
        area,
    );
}

/// A joint against its limits: `├──┼──●───┤`, zero marked, the value as a dot.
fn bar(v: f64, lo: f64, hi: f64, width: usize) -> (String, bool) {
    let width = width.max(3);
    let frac = |x: f64| ((x - lo) / (hi - lo)).clamp(0.0, 1.0);
    let pos = (frac(v) * (width - 1) as f64).round() as usize;
    let zero = (frac(0.0) * (width - 1) as f64).round() as usize;
    let mut s = String::with_capacity(width * 3);
    for i in 0..width {
        s.push(if i == pos {
            '●'
        } else if i == zero && lo < 0.0 && hi > 0.0 {
            '┼'
        } else {
            '─'
        });
    }
    let near = frac(v) < 0.05 || frac(v) > 0.95;
    (format!("├{s}┤"), near)
}

fn draw_arm(f: &mut Frame, area: Rect, m: &Model, ui: &Ui, arm: usize) {
    let name = if arm == 0 { "Left" } else { "Right" };
    // Samples older than this are not the present: the stage that publishes them is silent.
    const STALE_NS: u64 = 200_000_000;
    let age = |t_ns: u64| ui.now_ns.saturating_sub(t_ns);
    let target_stale = m
        .target
        .is_some_and(|t| age(t.header.t_stage_ns[stage::TELEOP]) > STALE_NS);
    let t = m.target.map(|t| t.arms[arm]);
    let engaged = !target_stale && t.is_some_and(|a| a.flags & flags::ENGAGED != 0);
    let mut state = if engaged {
        "ENGAGED".to_string()
    } else {
        "holding".to_string()
    };
    if let Some(a) = t {
        if a.flags & flags::ALIGNING != 0 {
            state = "aligning".into();
        }
        if a.flags & flags::CLUTCH != 0 {
            state.push_str(" clutch");
        }
        if a.flags & flags::VALID == 0 {
            state = "no target".into();
        }
    }
    if let (true, Some(t)) = (target_stale, m.target) {
        state = format!(
            "NO TARGETS for {:.1} s",
            age(t.header.t_stage_ns[stage::TELEOP]) as f64 * 1e-9
        );
    }
    let orient = match m.orientation_mode() {
        OrientationMode::Absolute => "abs",
        OrientationMode::Relative => "rel",
    };
    let title = format!(" {name}: {state} Kp {:.2} {orient} ", m.motion_scale());
    let block = Block::bordered().title(Span::styled(
        title,
        if engaged {
            Style::default()
                .fg(Color::Green)
                .add_modifier(Modifier::BOLD)
        } else {
            Style::default()
        },
    ));
    let inner = block.inner(area);
    f.render_widget(block, area);
    let mut lines = Vec::new();
    let deg = |r: f64| r.to_degrees();
    if let Some(ms) = m.master {
        let q = ms.arms[arm].q_rad;
        lines.push(Line::raw(format!(
            "master° {:+4.0}{:+4.0}{:+4.0}{:+5.0}{:+4.0}{:+5.0}",
            deg(q[0]),
            deg(q[1]),
            deg(q[2]),
            deg(q[3]),
            deg(q[4]),
            deg(q[5])
        )));
    } else {
        lines.push(Line::raw("master  -"));
    }
    let lim = &m.cfg.limits;
    let labels = ["θ1", "θ2", "d ", "θ4", "θ5", "θ6"];
    let j = m.joints.map(|j| j.arms[arm]);
    let bar_w = usize::from(inner.width).saturating_sub(14).max(3);
    for k in 0..6 {
        match j {
            Some(ja) if ja.flags & flags::VALID != 0 => {
                let v = ja.q[k];
                let (b, near) = bar(v, lim.q_min[k], lim.q_max[k], bar_w);
                let val = if k == 2 {
                    format!("{:+5.1}mm", v * 1e3)
                } else {
                    format!("{:+6.1}°", deg(v))
                };
                lines.push(Line::from(vec![
                    Span::raw(format!("{} {val} ", labels[k])),
                    Span::styled(
                        b,
                        if near {
                            Style::default().fg(Color::Red)
                        } else {
                            Style::default()
                        },
                    ),
                ]));
            }
            _ => lines.push(Line::raw(format!("{} -", labels[k]))),
        }
    }
    let track = m.tracking_mm[arm]
        .rms()
        .map(|e| format!("{e:.3}mm"))
        .unwrap_or_else(|| "-".into());
    let grip = j
        .map(|ja| format!("{:.0}°", deg(ja.grip_rad)))
        .unwrap_or_else(|| "-".into());
    let ins = j
        .map(|ja| format!("{:.1}mm", ja.q[2] * 1e3))
        .unwrap_or_else(|| "-".into());
    lines.push(Line::raw(format!("grip {grip} ins {ins} track {track}")));
    f.render_widget(Paragraph::new(lines), inner);
}

fn latency_line(m: &Model) -> String {
    let p = |q: f64| {
        m.latency_us
            .percentile(q)
            .map(|v| format!("{v:.0}"))
            .unwrap_or_else(|| "-".into())
    };
    format!(
        "end-to-end latency (5 s): p50 {} µs p99 {} µs max {} µs; lost {}",
        p(0.5),
        p(0.99),
        m.latency_us
            .max()
            .map(|v| format!("{v:.0}"))
            .unwrap_or_else(|| "-".into()),
        m.lost_samples
    )
}

fn draw_latency(f: &mut Frame, area: Rect, m: &Model, ui: &Ui) {
    let block = Block::bordered().title(format!(" {} ", latency_line(m)));
    let inner = block.inner(area);
    let cols = m.latency_us.columns(ui.now_ns, usize::from(inner.width));
    let data: Vec<u64> = cols.iter().map(|v| *v as u64).collect();
    f.render_widget(Sparkline::default().block(block).data(&data), area);
}

fn draw_log(f: &mut Frame, area: Rect, m: &Model, ui: &Ui, full: bool) {
    let title = if full {
        format!(
            " Event log ({} events; Up/Down/PgUp/PgDn scroll, End follows) ",
            m.events().len()
        )
    } else {
        " Events ".to_string()
    };
    let block = Block::bordered().title(title);
    let inner = block.inner(area);
    f.render_widget(block, area);
    draw_log_lines(f, inner, m, if full { ui.log_scroll } else { 0 });
}

fn draw_log_lines(f: &mut Frame, area: Rect, m: &Model, scroll: usize) {
    let h = usize::from(area.height);
    let ev = m.events();
    let end = ev
        .len()
        .saturating_sub(scroll.min(ev.len().saturating_sub(h.min(ev.len()))));
    let start = end.saturating_sub(h);
    let lines: Vec<Line> = ev
        .range(start..end)
        .map(|e| {
            Line::styled(
                format!("{} {}", clock(e.t_wall_ns), e.text),
                level_style(e.level),
            )
        })
        .collect();
    f.render_widget(Paragraph::new(lines), area);
}

fn draw_drive_table(f: &mut Frame, area: Rect, m: &Model, compact: bool) {
    let header = Row::new(["drive", "bus", "state", "position", "sent", "TPDO"])
        .style(Style::default().add_modifier(Modifier::BOLD));
    let rows: Vec<Row> = (0..DRIVES)
        .map(|k| {
            let (st, pos, sent, fresh) = match m.feedback {
                Some(fb) => (
                    fb.drives[k].state,
                    fb.drives[k].actual_counts.to_string(),
                    fb.sent_counts[k].to_string(),
                    if fb.drives[k].fresh == 1 {
                        "ok"
                    } else {
                        "missing"
                    },
                ),
                None => (255, "-".into(), "-".into(), "-"),
            };
            let style = match st {
                4 => Style::default().fg(Color::Green),
                5 => Style::default().fg(Color::Yellow),
                6 | 7 => Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
                _ => Style::default(),
            };
            Row::new(vec![
                Cell::from(m.drive_names.get(k).cloned().unwrap_or_default()),
                Cell::from(m.drive_bus.get(k).cloned().unwrap_or_default()),
                Cell::from(if st == 255 { "-" } else { state_name(st) }).style(style),
                Cell::from(pos),
                Cell::from(sent),
                Cell::from(fresh),
            ])
        })
        .collect();
    let widths = [
        Constraint::Length(13),
        Constraint::Length(4),
        Constraint::Length(14),
        Constraint::Length(9),
        Constraint::Length(9),
        Constraint::Length(7),
    ];
    let title = if compact {
        " Drives (CiA 402) "
    } else {
        " Drives: CiA 402 state, position actual, target sent (counts) "
    };
    f.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::bordered().title(title)),
        area,
    );
}

fn draw_buses(f: &mut Frame, area: Rect, m: &Model) {
    let lines: Vec<Line> = match &m.bus_loads {
        Ok(loads) => loads
            .iter()
            .map(|l| {
                let style = if l.load > l.budget {
                    level_style(Level::Error)
                } else {
                    Style::default()
                };
                Line::styled(
                    format!(
                        "{:<5} {} drives {:>6.1} µs/{} µs = {:>5.1} % (budget {:.0} %)",
                        l.interface,
                        l.drives,
                        l.us_per_cycle,
                        l.cycle_us,
                        l.load * 100.0,
                        l.budget * 100.0
                    ),
                    style,
                )
            })
            .collect(),
        Err(e) => vec![Line::styled(e.clone(), level_style(Level::Error))],
    };
    f.render_widget(
        Paragraph::new(lines)
            .block(Block::bordered().title(" Bus load, worst case (SYNC + RPDO + TPDO) ")),
        area,
    );
}

fn draw_drives(f: &mut Frame, area: Rect, m: &Model) {
    let bus_h = m.bus_loads.as_ref().map(|l| l.len()).unwrap_or(1) as u16 + 2;
    let [d, b] = Layout::vertical([Constraint::Min(0), Constraint::Length(bus_h)]).areas(area);
    draw_drive_table(f, d, m, false);
    draw_buses(f, b, m);
}

fn draw_parameters(f: &mut Frame, area: Rect, m: &Model, ui: &Ui) {
    let te = &m.cfg.teleop;
    let own = m.own();
    let kp = m.motion_scale();
    let verdict = ui
        .verdicts
        .iter()
        .find(|(k, _, _)| (*k - kp).abs() < 1e-9)
        .map(|(_, ok, t)| (if *ok { "stable" } else { "UNSTABLE" }, t.clone()))
        .unwrap_or(("?", String::new()));
    let tremor = m.tremor_cutoff_hz();
    let rows = vec![
        Row::new(vec![
            Cell::from("motion scale Kp"),
            Cell::from(format!("{kp:.2}")),
            Cell::from(
                own.scale
                    .map(|k| format!("{k:.2}"))
                    .unwrap_or_else(|| "-".into()),
            ),
            Cell::from(format!(
                "{:.2}..{:.2}",
                te.motion_scale_range[0], te.motion_scale_range[1]
            )),
            Cell::from("+ / -"),
            Cell::from(format!("{}: {}", verdict.0, verdict.1)),
        ]),
        Row::new(vec![
            Cell::from("grip amplitude"),
            Cell::from(format!("{:.2}", m.grip_amplitude())),
            Cell::from("-"),
            Cell::from(format!(
                "{:.2}..{:.2}",
                te.grip_amplitude_range[0], te.grip_amplitude_range[1]
            )),
            Cell::from("g / G"),
            Cell::from("slave grip = factor x master grip; ramps at 1/s"),
        ]),
        Row::new(vec![
            Cell::from("tremor cutoff"),
            Cell::from(if tremor == 0.0 {
                "off".to_string()
            } else {
                format!("{tremor:.1} Hz")
            }),
            Cell::from("-"),
            Cell::from(format!(
                "0 or {:.0}..{:.0} Hz",
                te.tremor_filter_cutoff_range_hz[0], te.tremor_filter_cutoff_range_hz[1]
            )),
            Cell::from("[ / ] / \\"),
            Cell::from("2nd-order low-pass on the master motion"),
        ]),
        Row::new(vec![
            Cell::from("orientation mode"),
            Cell::from(match m.orientation_mode() {
                OrientationMode::Absolute => "absolute",
                OrientationMode::Relative => "relative",
            }),
            Cell::from("-"),
            Cell::from("absolute|relative"),
            Cell::from("o"),
            Cell::from("only while no arm is engaged"),
        ]),
    ];
    let widths = [
        Constraint::Length(17),
        Constraint::Length(9),
        Constraint::Length(7),
        Constraint::Length(17),
        Constraint::Length(9),
        Constraint::Min(10),
    ];
    let [t, v] = Layout::vertical([Constraint::Length(7), Constraint::Min(0)]).areas(area);
    f.render_widget(
        Table::new(rows, widths)
            .header(
                Row::new(["parameter", "setting", "yours", "range", "keys", "note"])
                    .style(Style::default().add_modifier(Modifier::BOLD)),
            )
            .block(Block::bordered().title(
                " Run-time parameters (sent to the watchdog, applied by teleop without a jump) ",
            )),
        t,
    );
    let mut lines = vec![Line::raw(format!(
        "Llewellyn's absolute stability (eqs. 28-37, `microhand stability`): largest stable Kp {:.3}",
        ui.max_stable_scale
    ))];
    for (k, ok, text) in &ui.verdicts {
        let mark = if (*k - kp).abs() < 1e-9 { ">" } else { " " };
        lines.push(Line::styled(
            format!(
                "{mark} Kp {k:.2}: {} {text}",
                if *ok { "stable  " } else { "UNSTABLE" }
            ),
            if *ok {
                Style::default()
            } else {
                level_style(Level::Warn)
            },
        ));
    }
    f.render_widget(
        Paragraph::new(lines)
            .block(Block::bordered().title(" Stability verdict of the scales within reach ")),
        v,
    );
}

fn score_lines(s: &Score) -> Vec<Line<'static>> {
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into());
    vec![
        Line::raw(format!(
            "completion time     {:.2} s ({:?})",
            s.completion_time_s, s.ended_by
        )),
        Line::raw(format!(
            "path length         left {:.1} mm   right {:.1} mm",
            s.path_length_m[0] * 1e3,
            s.path_length_m[1] * 1e3
        )),
        Line::raw(format!(
            "economy of motion   {:.1} mm (both tool tips)",
            s.economy_of_motion_m * 1e3
        )),
        Line::raw(format!(
            "clutch uses         left {}   right {}",
            s.clutch_uses[0], s.clutch_uses[1]
        )),
        Line::raw(format!(
            "tracking error RMS  left {} mm   right {} mm   (max {} / {} mm)",
            opt(s.tracking_rms_mm[0]),
            opt(s.tracking_rms_mm[1]),
            opt(s.tracking_max_mm[0]),
            opt(s.tracking_max_mm[1])
        )),
        Line::raw(format!(
            "interruptions       {}   lost samples {}",
            s.interruptions, s.lost_samples
        )),
    ]
}

fn draw_training(f: &mut Frame, area: Rect, m: &Model, ui: &Ui) {
    let mut lines = vec![Line::raw(format!(
        "task: {}   history: {}",
        ui.task
            .as_deref()
            .unwrap_or("attached (operator ends the attempt with x)"),
        ui.history_path.as_deref().unwrap_or("-")
    ))];
    match &m.attempt {
        None => lines.push(Line::raw(
            "no attempt: press s to arm one (it starts at the next engagement)",
        )),
        Some(a) => {
            let phase = match a.phase() {
                Phase::Waiting => {
                    "waiting for the first engagement (press and release the clutch)".to_string()
                }
                Phase::Running => {
                    format!("RUNNING {:.1} s (x finishes now)", a.elapsed_s(ui.now_ns))
                }
                Phase::Done => {
                    "DONE: scored and written to the history (s arms a new attempt)".to_string()
                }
            };
            lines.push(Line::styled(
                phase,
                Style::default().add_modifier(Modifier::BOLD),
            ));
            lines.push(Line::raw(""));
            let s = a.score().cloned().unwrap_or_else(|| a.partial(ui.now_ns));
            lines.extend(score_lines(&s));
        }
    }
    if let Some(b) = &ui.best {
        lines.push(Line::raw(""));
        lines.push(Line::raw(format!(
            "best earlier attempt ({} {}): {:.2} s, economy {:.1} mm, {} clutch uses",
            b.trainee,
            b.time_utc,
            b.score.completion_time_s,
            b.score.economy_of_motion_m * 1e3,
            b.score.clutch_uses[0] + b.score.clutch_uses[1]
        )));
    }
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" Training: skill assessment ")),
        area,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use microhand_types::sample::{JointSample, SafetySample, TargetSample};
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;

    fn model() -> Model {
        let cfg = Config::default_description().unwrap();
        let mut m = Model::new(&cfg, 42).unwrap();
        m.on_processes(
            crate::hmi::procs::roles(&cfg)
                .into_iter()
                .map(|role| ProcessRow {
                    role,
                    state: ProcState::Alive,
                    pid: Some(1),
                    kernel_state: Some('S'),
                    cycles: Some(1000),
                    output_age_ms: Some(0.4),
                    report_age_ms: Some(10.0),
                    errors: Some(0),
                    cpu_percent: Some(3.0),
                })
                .collect(),
            0,
        );
        m.on_safety(
            &SafetySample {
                motion_permitted: 1,
                ..SafetySample::default()
            },
            0,
            0,
        );
        let mut t = TargetSample::default();
        t.arms[1].flags = flags::VALID | flags::ENGAGED;
        t.motion_scale = 0.5;
        m.on_target(&t, 0);
        let mut j = JointSample::default();
        j.arms[1].flags = flags::VALID;
        j.arms[1].q = [0.1, -0.2, 0.05, 0.0, 0.3, -0.3];
        m.on_joints(&j);
        m
    }

    fn screen(m: &Model, page: Page, w: u16, h: u16) -> String {
        let mut term = Terminal::new(TestBackend::new(w, h)).unwrap();
        let ui = Ui {
            page: Some(page),
            prefix: "microhand".into(),
            verdicts: vec![(0.5, true, "margin 0.4".into())],
            max_stable_scale: 1.9,
            ..Ui::default()
        };
        term.draw(|f| draw(f, m, &ui)).unwrap();
        let buf = term.backend().buffer().clone();
        let mut out = String::new();
        for y in 0..h {
            for x in 0..w {
                out.push_str(buf[(x, y)].symbol());
            }
            out.push('\n');
        }
        out
    }

    #[test]
    fn every_page_draws_at_every_size_without_panicking() {
        let m = model();
        for (w, h) in [(80, 24), (200, 60), (120, 40), (20, 5), (1, 1)] {
            for p in Page::ALL {
                screen(&m, p, w, h);
            }
        }
    }

    #[test]
    fn the_overview_at_80x24_shows_the_essentials() {
        let s = screen(&model(), Page::Overview, 80, 24);
        for needle in [
            "MOTION PERMITTED",
            "teleop",
            "watchdog",
            "drive-sim x9",
            "Right: ENGAGED",
            "Left: no target",
            "E-STOP",
            "5 Log",
            "latency",
        ] {
            assert!(s.contains(needle), "{needle:?} missing:\n{s}");
        }
    }

    #[test]
    fn camera_mode_is_shown_in_the_banner_and_the_parameters() {
        let mut m = model();
        m.on_safety(
            &SafetySample {
                motion_permitted: 1,
                mode: mode::CAMERA,
                ..SafetySample::default()
            },
            0,
            0,
        );
        let s = screen(&m, Page::Overview, 120, 40);
        assert!(s.contains("CAMERA CONTROL"), "{s}");
        let s = screen(&m, Page::Overview, 200, 60);
        assert!(s.contains("mode camera"), "{s}");
    }

    #[test]
    fn the_overview_at_200x60_adds_drives_buses_latency_and_events() {
        let s = screen(&model(), Page::Overview, 200, 60);
        for needle in [
            "Drives (CiA 402)",
            "right.m4",
            "Bus load",
            "mh6",
            "end-to-end latency",
            "Events",
            "Watchdog",
            "θ5",
            "drive-sim-6",
        ] {
            assert!(s.contains(needle), "{needle:?} missing:\n{s}");
        }
    }

    #[test]
    fn a_latched_estop_says_why() {
        let mut m = model();
        m.on_safety(
            &SafetySample {
                estop_latched: 1,
                reason: microhand_types::sample::reason::ESTOP_COMMAND,
                ..SafetySample::default()
            },
            1,
            1,
        );
        let s = screen(&m, Page::Overview, 80, 24);
        assert!(s.contains("E-STOP LATCHED: estop_command"), "{s}");
        let s = screen(&m, Page::Parameters, 120, 30);
        assert!(
            s.contains("largest stable Kp 1.900") && s.contains("motion scale Kp"),
            "{s}"
        );
    }

    #[test]
    fn a_hold_is_shown_as_a_hold_and_the_permit_with_holds_and_availability() {
        let mut m = model();
        m.on_safety(
            &SafetySample {
                hold: 1,
                reason: microhand_types::sample::reason::STAGE_LATE,
                holds: 4,
                ..SafetySample::default()
            },
            1,
            1,
        );
        let s = screen(&m, Page::Overview, 200, 60);
        assert!(s.contains("HOLD (not latched): stage_late"), "{s}");
        m.on_safety(
            &SafetySample {
                motion_permitted: 1,
                holds: 4,
                engaged_cycles: 10_000,
                engaged_permitted_cycles: 9_990,
                ..SafetySample::default()
            },
            2,
            2,
        );
        let s = screen(&m, Page::Overview, 200, 60);
        assert!(s.contains("4 holds, availability 99.90 %"), "{s}");
    }

    #[test]
    fn an_arm_whose_targets_stopped_coming_says_so() {
        let m = model();
        let mut term = Terminal::new(TestBackend::new(120, 40)).unwrap();
        let ui = Ui {
            page: Some(Page::Overview),
            now_ns: 3_000_000_000,
            ..Ui::default()
        };
        term.draw(|f| draw(f, &m, &ui)).unwrap();
        let buf = term.backend().buffer().clone();
        let text: String = (0..40u16)
            .flat_map(|y| (0..120u16).map(move |x| (x, y)))
            .map(|p| buf[p].symbol().to_string())
            .collect();
        assert!(text.contains("Right: NO TARGETS for 3.0 s"), "{text}");
        assert!(!text.contains("ENGAGED"));
    }

    #[test]
    fn bars_mark_the_value_and_zero() {
        let (b, near) = bar(0.0, -1.0, 1.0, 5);
        assert_eq!(b, "├──●──┤");
        assert!(!near);
        let (b, near) = bar(1.0, -1.0, 1.0, 5);
        assert_eq!(b, "├──┼─●┤");
        assert!(near);
        assert_eq!(clock(3_723_004_000_000), "01:02:03.004");
    }
}
