//! `microhand link`, the user-space link emulator, as a process between two UDP peers on
//! loopback: every datagram that passes is delayed by at least the delay, the share lost is the
//! configured one, and the counters it prints at SIGTERM match what the peers saw.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::Proc;
use std::net::{SocketAddr, UdpSocket};
use std::process::Command;
use std::time::{Duration, Instant};

/// `microhand link` on loopback ports of its choosing, to side B at `to`, with `params`.
fn link(to: &str, params: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.args([
        "link",
        "--listen-a",
        "127.0.0.1:0",
        "--listen-b",
        "127.0.0.1:0",
        "--to",
        to,
    ])
    .args(params);
    c
}

#[test]
fn the_link_delays_and_thins_the_datagrams_it_relays() {
    let side_a = UdpSocket::bind("127.0.0.1:0").unwrap();
    let side_b = UdpSocket::bind("127.0.0.1:0").unwrap();
    side_b
        .set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let to = side_b.local_addr().unwrap().to_string();
    let c = link(
        &to,
        &[
            "--delay-ms",
            "10",
            "--jitter-ms",
            "2",
            "--loss",
            "0.2",
            "--seed",
            "3",
        ],
    );
    let mut p = Proc::spawn(c, None);
    p.wait_for_stdout("microhand-ready", Duration::from_secs(20));
    // "link 127.0.0.1:P -> ...": where side A sends.
    let out = p.stdout();
    let a_addr: SocketAddr = out
        .split_whitespace()
        .nth(1)
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| p.fail(&format!("no address in {out:?}")));
    let n = 500u32;
    let start = Instant::now();
    // Side B reads as the datagrams come (500 queued datagrams would overflow its buffer).
    let receiver = std::thread::spawn(move || {
        let mut got = Vec::new();
        let mut buf = [0u8; 16];
        while let Ok((len, _)) = side_b.recv_from(&mut buf) {
            assert_eq!(len, 4);
            got.push((
                u32::from_le_bytes(buf[..4].try_into().unwrap()),
                start.elapsed(),
            ));
        }
        got
    });
    let mut sent_at = Vec::new();
    for k in 0..n {
        sent_at.push(start.elapsed());
        side_a.send_to(&k.to_le_bytes(), a_addr).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    let got = receiver.join().unwrap();
    for (k, at) in &got {
        // At least the delay minus the jitter after it was sent.
        let sent = sent_at[*k as usize];
        assert!(
            *at >= sent + Duration::from_millis(8),
            "datagram {k} after {:?}",
            *at - sent
        );
    }
    let got: Vec<u32> = got.into_iter().map(|(k, _)| k).collect();
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(10));
    assert!(st.success(), "{st}\n{}", p.stderr());
    let out = p.stdout();
    assert!(
        got.windows(2).all(|w| w[0] < w[1]),
        "reordered: {got:?}\n{out}"
    );
    let lost = f64::from(n - got.len() as u32) / f64::from(n);
    assert!((lost - 0.2).abs() < 0.06, "lost {lost} of {n}\n{out}");
    assert!(
        out.contains(&format!("forwarded a->b {} b->a 0", got.len())),
        "{out}"
    );
    assert!(
        out.contains(&format!("lost a->b {} b->a 0", n as usize - got.len())),
        "{out}"
    );
}

#[test]
fn impossible_links_are_refused_before_anything_binds() {
    let c = link("127.0.0.1:9", &["--delay-ms", "1", "--jitter-ms", "5"]);
    let (st, _, err) = microhand_testkit::run(c, None, Duration::from_secs(20));
    assert!(!st.success());
    assert!(err.contains("jitter"), "{err}");
}
