//! The commander's console in a real headless browser (Debian's `chromium`, driven through
//! `chromedriver`'s WebDriver API): the page loads, shows the followed copy's situation, and
//! a correction and an assignment made in the page come back over Zenoh as the intention
//! an actor receives; requests without the console's token, from another site or by a
//! DNS name, or not in JSON, change nothing. `.ci/run` installs both packages where they
//! are missing.
//!
//! Set `USG_CONSOLE_SCREENSHOT=FILE.png` to keep the page's screenshot.

use serde_json::{Value, json};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use usg_bus_schema::{self as bus, Keys, Order, Source};
use usg_commander::{CopyId, situation};
use usg_sim::{Scenario, World};
use zenoh::Wait;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// One HTTP/1.1 exchange (Connection: close) with JSON: status and body.
fn http(port: u16, method: &str, path: &str, body: Option<&Value>) -> (u16, String) {
    let host = format!("127.0.0.1:{port}");
    let head = [
        ("Host", host.as_str()),
        ("Content-Type", "application/json"),
    ];
    request(port, method, path, &head, body)
}

/// One HTTP/1.1 exchange with exactly these headers (and Content-Length): status and body.
fn request(
    port: u16,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: Option<&Value>,
) -> (u16, String) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connecting");
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let mut head = format!("{method} {path} HTTP/1.1\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    write!(
        s,
        "{head}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    // Read the head, then exactly the body it announces (chromedriver keeps connections
    // open, so reading to the end would wait for its timeout).
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    let head_end = loop {
        if let Some(k) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break k + 4;
        }
        let n = s.read(&mut chunk).unwrap();
        assert!(n > 0, "connection closed before the head");
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).to_ascii_lowercase();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let length = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse::<usize>().ok());
    let chunked = head.contains("transfer-encoding: chunked");
    let mut body = buf[head_end..].to_vec();
    loop {
        let done = match length {
            Some(n) => body.len() >= n,
            None if chunked => body.ends_with(b"0\r\n\r\n"),
            None => false,
        };
        if done {
            break;
        }
        let n = s.read(&mut chunk).unwrap();
        if n == 0 {
            break;
        }
        body.extend_from_slice(&chunk[..n]);
    }
    let mut text = String::from_utf8_lossy(&body).into_owned();
    if chunked {
        let mut b = String::new();
        let mut r = text.as_str();
        while let Some((len, tail)) = r.split_once("\r\n") {
            let n = usize::from_str_radix(len.trim(), 16).unwrap_or(0);
            if n == 0 || tail.len() < n {
                break;
            }
            b.push_str(&tail[..n]);
            r = tail[n..].trim_start_matches("\r\n");
        }
        text = b;
    }
    (status, text)
}

/// A WebDriver command; its `value`.
fn wd(port: u16, method: &str, path: &str, body: Option<Value>) -> Value {
    let (status, text) = http(port, method, path, body.as_ref());
    let v: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
    assert!(status == 200, "WebDriver {method} {path}: {status} {text}");
    v["value"].clone()
}

fn until<T>(limit: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if let Some(v) = f() {
            return v;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("{what} did not happen within {limit:?}");
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let (mut out, mut acc, mut bits) = (Vec::new(), 0u32, 0);
    for v in s.bytes().filter_map(val) {
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    out
}

/// The console's token, as an operator reads it: from the address the commander logs on
/// `stderr` (kept drained to its end).
fn console_token(stderr: std::process::ChildStderr) -> String {
    let (token_tx, token_rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::BufRead::lines(std::io::BufReader::new(stderr)).map_while(Result::ok) {
            if let Some((_, t)) = line.split_once("/?token=") {
                let t: String = t.chars().take_while(|c| c.is_ascii_hexdigit()).collect();
                let _ = token_tx.send(t);
            }
        }
    });
    let token = token_rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the commander logging its console's address");
    assert_eq!(token.len(), 32, "a 128-bit token: {token}");
    token
}

/// A JSON request to the console on `port` as its page sends it, with `token`.
fn with_token(
    port: u16,
    token: &str,
    method: &str,
    path: &str,
    body: Option<&Value>,
) -> (u16, String) {
    let host = format!("127.0.0.1:{port}");
    let head = [
        ("Host", host.as_str()),
        ("Content-Type", "application/json"),
        ("X-Usg-Token", token),
    ];
    request(port, method, path, &head, body)
}

/// Whoever lacks the token, or calls from another site or by another name, or sends
/// something other than JSON, changes nothing: each forged answer to request 7 is
/// refused before it is read (the browser answers request 7 below, so one let through
/// would fail the test there).
fn forgeries_change_nothing(port: u16, token: &str) {
    let forged = json!({"request": 7, "hold_s": 5.0});
    let own = format!("127.0.0.1:{port}");
    let rebound = format!("console.example.net:{port}");
    let evil_origin = "http://evil.example.com".to_string();
    let wrong = "0".repeat(32);
    let cases: [(&str, Vec<(&str, &str)>, u16); 6] = [
        (
            "no token",
            vec![("Host", &own), ("Content-Type", "application/json")],
            401,
        ),
        (
            "a wrong token",
            vec![
                ("Host", &own),
                ("Content-Type", "application/json"),
                ("X-Usg-Token", &wrong),
            ],
            401,
        ),
        (
            "another site's page",
            vec![
                ("Host", &own),
                ("Origin", &evil_origin),
                ("Content-Type", "application/json"),
                ("X-Usg-Token", token),
            ],
            403,
        ),
        (
            "a rebound DNS name",
            vec![
                ("Host", &rebound),
                ("Content-Type", "application/json"),
                ("X-Usg-Token", token),
            ],
            403,
        ),
        (
            "no Host",
            vec![("Content-Type", "application/json"), ("X-Usg-Token", token)],
            403,
        ),
        (
            "a form's text/plain",
            vec![
                ("Host", &own),
                ("Content-Type", "text/plain"),
                ("X-Usg-Token", token),
            ],
            415,
        ),
    ];
    for (what, head, want) in &cases {
        let (st, body) = request(port, "POST", "/answer", head, Some(&forged));
        assert_eq!(st, *want, "{what}: {body}");
    }
    let (st, _) = request(port, "GET", "/state", &[("Host", &own)], None);
    assert_eq!(st, 401, "the state without a token");
    let (st, _) = request(port, "GET", "/", &[("Host", &own)], None);
    assert_eq!(st, 401, "the page without a token");
    let state: Value =
        serde_json::from_str(&with_token(port, token, "GET", "/state", None).1).unwrap();
    assert_eq!(state["denied"], cases.len() as u64 + 2, "{state}");
    assert_eq!(
        (state["answered"].as_u64(), state["refused"].as_u64()),
        (Some(0), Some(0))
    );
    assert!(
        state["queue"].to_string().contains("\"request\":7"),
        "{state}"
    );
}

/// A commander with its console on `page_port`, on the bus at `bus_port`, logging its
/// interactions to `log`; with the console's token, as an operator reads it from the
/// address the commander logs.
fn start_commander(
    run: &str,
    bus_port: u16,
    page_port: u16,
    log: &std::path::Path,
) -> (Killed, String) {
    let mut commander = Killed(
        Command::new(env!("CARGO_BIN_EXE_usg"))
            .args([
                "commander",
                "--run",
                run,
                "--listen",
                &format!("tcp/127.0.0.1:{bus_port}"),
                "--console",
                &format!("127.0.0.1:{page_port}"),
                "--console-timeout",
                "120",
                "--no-fallback",
                "--log",
                log.to_str().unwrap(),
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let token = console_token(commander.0.stderr.take().unwrap());
    (commander, token)
}

/// A peer session connected to `bus_port` only: the test's actor.
fn actor_session(bus_port: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5(
        "connect/endpoints",
        &format!("[\"tcp/127.0.0.1:{bus_port}\"]"),
    )
    .unwrap();
    zenoh::open(c).wait().unwrap()
}

/// Actor 0's copy 0 of scenario 1, ten seconds in, with UGV 1 seen 3 s ago (a belief with
/// 27.6 m of uncertainty for the page to draw), and its situation report for request 7.
fn reported_copy() -> (World, bus::SituationReport) {
    let mut world = World::new(&Scenario::resolve("1").unwrap(), 42);
    for _ in 0..100 {
        world.step(&[0.3; 6], &[0.0; 4]);
    }
    let id = CopyId {
        actor_id: 0,
        env: 0,
    };
    let seen = world.step_index() - 30;
    world.tell(
        1,
        usg_sim::world::V2::new(40.0, 110.0),
        Some(usg_sim::world::V2::new(5.0, -3.0)),
        seen,
    );
    let report = situation::report(&world, id, 7, vec![]);
    assert!(report.ugvs[1].uncertainty.is_some());
    (world, report)
}

/// A headless Chromium session through chromedriver on `port`; closed however the test
/// ends, so a failing run leaves no browser behind (killing chromedriver alone orphans it).
struct Browser {
    port: u16,
    sid: String,
    /// Dropped after the session is closed ([`Drop`] runs before the fields go).
    _driver: Killed,
}

impl Browser {
    /// Starts chromedriver on `port` and a browser with its profile in `profile`.
    fn start(port: u16, profile: &std::path::Path) -> Browser {
        let driver = Killed(
            Command::new("/usr/bin/chromedriver")
                .arg(format!("--port={port}"))
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        );
        until(Duration::from_secs(30), "chromedriver", || {
            (TcpStream::connect(("127.0.0.1", port)).is_ok()
                && http(port, "GET", "/status", None).0 == 200)
                .then_some(())
        });
        let caps = json!({"capabilities": {"alwaysMatch": {"goog:chromeOptions": {
            "binary": "/usr/bin/chromium",
            "args": ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                     "--no-first-run", "--disable-background-networking",
                     "--disable-component-update", "--disable-sync", "--window-size=1100,900",
                     format!("--user-data-dir={}", profile.display())]
        }}}});
        let sid = wd(port, "POST", "/session", Some(caps))["sessionId"]
            .as_str()
            .unwrap()
            .to_string();
        Browser {
            port,
            sid,
            _driver: driver,
        }
    }

    /// A WebDriver command on this session.
    fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        wd(
            self.port,
            method,
            &format!("/session/{}{path}", self.sid),
            body,
        )
    }

    fn open(&self, url: &str) {
        self.cmd("POST", "/url", Some(json!({ "url": url })));
    }

    /// The element id of the first match of `css`.
    fn find(&self, css: &str) -> String {
        let v = self.cmd(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v.as_object()
            .and_then(|o| o.values().next())
            .and_then(|e| e.as_str())
            .unwrap()
            .to_string()
    }

    fn text(&self, css: &str) -> String {
        let e = self.find(css);
        self.cmd("GET", &format!("/element/{e}/text"), None)
            .as_str()
            .unwrap_or("")
            .to_string()
    }

    fn click(&self, css: &str) {
        let e = self.find(css);
        self.cmd("POST", &format!("/element/{e}/click"), Some(json!({})));
    }

    /// A mouse click `dx` px right of and `dy` px below the centre of element `css`.
    fn click_off_centre(&self, css: &str, dx: f64, dy: f64) {
        let e = self.find(css);
        let rect = self.cmd("GET", &format!("/element/{e}/rect"), None);
        let (cx, cy) = (
            rect["x"].as_f64().unwrap() + rect["width"].as_f64().unwrap() / 2.0,
            rect["y"].as_f64().unwrap() + rect["height"].as_f64().unwrap() / 2.0,
        );
        self.cmd(
            "POST",
            "/actions",
            Some(json!({"actions": [{"type": "pointer", "id": "mouse",
            "parameters": {"pointerType": "mouse"},
            "actions": [
                {"type": "pointerMove", "duration": 0, "origin": "viewport",
                 "x": (cx + dx).round() as i64, "y": (cy + dy).round() as i64},
                {"type": "pointerDown", "button": 0},
                {"type": "pointerUp", "button": 0}
            ]}]})),
        );
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if TcpStream::connect(("127.0.0.1", self.port)).is_ok() {
            let _ = http(self.port, "DELETE", &format!("/session/{}", self.sid), None);
        }
    }
}

/// Stops the commander with SIGTERM and returns its summary line and all it printed.
fn stop_commander(mut commander: Killed) -> (Value, String) {
    let _ = Command::new("kill")
        .args(["-TERM", &commander.0.id().to_string()])
        .status();
    let t0 = Instant::now();
    while commander.0.try_wait().unwrap().is_none() && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut out = String::new();
    commander
        .0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let summary: Value = serde_json::from_str(out.lines().last().unwrap_or("{}")).unwrap();
    (summary, out)
}

#[test]
fn a_correction_made_in_the_console_reaches_the_actor() {
    for bin in ["/usr/bin/chromium", "/usr/bin/chromedriver"] {
        assert!(
            std::path::Path::new(bin).exists(),
            "{bin} is missing: `apt-get install chromium chromium-driver` (.ci/run does)"
        );
    }
    let (bus_port, page_port, wd_port) = (free_port(), free_port(), free_port());
    let run = "t-console";
    let dir = std::env::temp_dir().join(format!("usg-console-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("interactions.jsonl");
    let (commander, token) = start_commander(run, bus_port, page_port, &log);
    let page = |method: &str, path: &str, body: Option<&Value>| {
        with_token(page_port, &token, method, path, body)
    };
    // The test plays the actor: its own session, its report, its answers.
    let session = actor_session(bus_port);
    let keys = Keys::new(run).unwrap();
    let answers = session
        .declare_subscriber(keys.intention(0))
        .wait()
        .unwrap();
    let (mut world, report) = reported_copy();
    let arena = report.arena;
    // Until the console has it (the commander may still be starting).
    until(
        Duration::from_secs(30),
        "the console showing the report",
        || {
            session
                .put(keys.report(0), bus::encode_json(&report))
                .wait()
                .unwrap();
            let ok = TcpStream::connect(("127.0.0.1", page_port)).is_ok()
                && page("GET", "/state", None).1.contains("\"request\":7");
            ok.then_some(())
        },
    );

    forgeries_change_nothing(page_port, &token);
    let browser = Browser::start(wd_port, &dir.join("chromium-profile"));
    browser.open(&format!("http://127.0.0.1:{page_port}/?token={token}"));
    // The page shows the copy, and the request waits in its queue.
    until(Duration::from_secs(20), "the page showing the copy", || {
        browser
            .text("#status")
            .contains("actor 0 env 0")
            .then_some(())
    });
    until(Duration::from_secs(10), "the request in the queue", || {
        browser.text("#queue").contains("request 7").then_some(())
    });
    // Correct UGV 0: its button, then a click on the map 100 px right of and 60 px above
    // the canvas's centre (600 px for the arena's width).
    browser.click("#move-0");
    browser.click_off_centre("#canvas", 100.0, -60.0);
    let k = 600.0 / arena[0].max(arena[1]);
    let want = [(300.0 + 100.0) / k, (600.0 - (300.0 - 60.0)) / k];
    until(Duration::from_secs(5), "the correction shown", || {
        browser.text("#corrections").contains("UGV 0").then_some(())
    });
    // UAV 0 → UGV 0, UGV 0 first, and send.
    browser.click("#assign-0 option[value=\"0\"]");
    browser.click("#priority option[value=\"0\"]");
    if let Ok(path) = std::env::var("USG_CONSOLE_SCREENSHOT") {
        let png = browser.cmd("GET", "/screenshot", None);
        std::fs::write(&path, base64_decode(png.as_str().unwrap())).unwrap();
    }
    browser.click("#send");
    until(Duration::from_secs(10), "the page confirming", || {
        browser.text("#result").contains("sent").then_some(())
    });

    // What the actor receives.
    let sample = answers
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .expect("an answer on the actor's key");
    let i: bus::Intention = bus::decode_json(&sample.payload().to_bytes()).unwrap();
    assert_eq!(
        (i.source, i.request, i.priority),
        (Source::Human, 7, Some(0))
    );
    let p = i.supplements[0].pos.unwrap();
    assert!(
        (p[0] - want[0]).abs() < 1.0 && (p[1] - want[1]).abs() < 1.0,
        "{p:?}, want {want:?}"
    );
    assert!(
        i.orders
            .iter()
            .any(|o| o.uav == 0 && o.order == Order::Track { ugv: 0 })
    );
    // Folded into the copy, it moves the group's belief of UGV 0 there.
    situation::apply(&mut world, &i).unwrap();
    let b = world.intel()[0].last_pos;
    assert!((b.x - p[0]).abs() < 1e-9 && (b.y - p[1]).abs() < 1e-9);
    // The request is answered: a second answer to it is refused, and the log has it.
    let (st, body) = page(
        "POST",
        "/answer",
        Some(&json!({"request": 7, "hold_s": 5.0})),
    );
    assert_eq!(st, 409, "{body}");
    let (st, body) = page("POST", "/answer", Some(&json!({"nonsense": 1})));
    assert_eq!(st, 400, "{body}");
    let (summary, out) = stop_commander(commander);
    assert_eq!(summary["human"], 1, "{out}");
    let logged = std::fs::read_to_string(&log).unwrap();
    assert!(logged.contains("\"outcome\":\"human\""), "{logged}");
    let _ = std::fs::remove_dir_all(&dir);
}
