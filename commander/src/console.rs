//! The commander's console: a web page served by the commander itself (one port, plain
//! HTTP, no separate front-end build) where a person follows one simulator copy and answers
//! its requests.
//!
//! * `GET /` — the page (`console.html`, compiled in);
//! * `GET /state` — JSON: the followed copy, its latest situation report, the UAVs' trail
//!   over the last reports, the queue of its unanswered requests and the counts;
//! * `POST /answer` — JSON [`HumanAnswer`]: corrections of UGV positions, UAV assignments,
//!   a priority and how long it holds; the service turns it into an [`Intention`] of source
//!   `human` for the request it names.
//!
//! Requests of other copies, and those of the followed copy nobody answers within the
//! console's timeout, fall back to the oracle where it has the ground truth, or expire; the
//! service counts both.
//!
//! The console is closed to everyone but the person given its address ([`Access`]): every
//! request carries the run's console token (`?token=` in the address the commander logs at
//! start, then the `X-Usg-Token` header the page sends), its `Host` must name the machine
//! by address or as `localhost` (no DNS name another site could rebind), a browser's
//! `Origin` must be the console's own, answers must be `application/json`, and at most
//! [`MAX_CONNECTIONS`] connections are served at once. A refused request changes nothing
//! and is counted (`denied`).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};
use usg_bus_schema::{
    Intention, Order, SCHEMA_VERSION, SituationReport, Source, Supplement, UavOrder,
};

const PAGE: &str = include_str!("console.html");
/// The largest request the console reads, bytes.
const MAX_REQUEST: usize = 64 << 10;
/// Reports of the followed copy kept for the UAVs' trail.
const TRAIL: usize = 60;
/// Connections served at once; more are answered 503 and closed.
pub const MAX_CONNECTIONS: usize = 32;
/// The header the page sends its token in.
pub const TOKEN_HEADER: &str = "x-usg-token";

/// Who may use the console: whoever holds its token.
#[derive(Clone)]
pub struct Access {
    token: String,
}

impl std::fmt::Debug for Access {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Access { token: <hidden> }")
    }
}

impl Access {
    /// A fresh token of 128 bits from the operating system's randomness.
    pub fn random() -> Result<Access, String> {
        let mut b = [0u8; 16];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut b))
            .map_err(|e| format!("reading /dev/urandom for the console token: {e}"))?;
        Ok(Access {
            token: b.iter().map(|x| format!("{x:02x}")).collect(),
        })
    }

    /// A token the operator chose (for a cluster whose console address is written down
    /// beforehand): 16 to 128 characters of `A–Z a–z 0–9 - _`.
    pub fn with_token(token: &str) -> Result<Access, String> {
        let ok = (16..=128).contains(&token.len())
            && token
                .bytes()
                .all(|c| c.is_ascii_alphanumeric() || c == b'-' || c == b'_');
        if !ok {
            return Err(format!(
                "the console token must be 16 to 128 characters of A-Z a-z 0-9 - _ (got {} characters)",
                token.len()
            ));
        }
        Ok(Access {
            token: token.into(),
        })
    }

    /// The token, for the address the commander logs.
    pub fn token(&self) -> &str {
        &self.token
    }

    /// Whether `given` is the token, compared in time independent of where they differ.
    fn admits(&self, given: &str) -> bool {
        let (a, b) = (self.token.as_bytes(), given.as_bytes());
        a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
    }
}

/// Whether a `Host` header names this machine in a way no other site can take over: an IP
/// address or `localhost`, with or without a port.
fn host_allowed(host: &str) -> bool {
    let name = if let Some(v6) = host.strip_prefix('[') {
        match v6.split_once(']') {
            Some((addr, rest)) if rest.is_empty() || rest.starts_with(':') => {
                return addr.parse::<std::net::Ipv6Addr>().is_ok();
            }
            _ => return false,
        }
    } else {
        host.rsplit_once(':').map_or(host, |(h, _)| h)
    };
    name.eq_ignore_ascii_case("localhost") || name.parse::<std::net::Ipv4Addr>().is_ok()
}

/// What was wrong with a request's credentials, as the status and the reason sent back.
fn check(
    access: &Access,
    method: &str,
    target: &str,
    h: &Headers,
) -> Result<(), (&'static str, String)> {
    let host = h.host.as_deref().unwrap_or("");
    if !host_allowed(host) {
        return Err((
            "403 Forbidden",
            format!("Host {host:?} is not this machine's address or localhost"),
        ));
    }
    if let Some(o) = &h.origin {
        let own = format!("http://{host}");
        if !o.eq_ignore_ascii_case(&own) {
            return Err((
                "403 Forbidden",
                format!("a request from {o:?}: only the console's own page ({own}) may call it"),
            ));
        }
    }
    let query = target.split_once('?').map_or("", |(_, q)| q);
    let from_query = query
        .split('&')
        .find_map(|kv| kv.strip_prefix("token="))
        .unwrap_or("");
    let given = h.token.as_deref().unwrap_or(from_query);
    if !access.admits(given) {
        return Err((
            "401 Unauthorized",
            "no console token, or not this console's (the address the commander logged at start has it)".into(),
        ));
    }
    if method == "POST"
        && !h
            .content_type
            .as_deref()
            .is_some_and(|t| t.split(';').next().unwrap_or("").trim() == "application/json")
    {
        return Err((
            "415 Unsupported Media Type",
            "an answer must be sent as application/json".into(),
        ));
    }
    Ok(())
}

/// The request headers the console reads.
#[derive(Default)]
struct Headers {
    len: usize,
    host: Option<String>,
    origin: Option<String>,
    token: Option<String>,
    content_type: Option<String>,
}

/// What a person sends from the page for one request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HumanAnswer {
    /// The request answered.
    pub request: u64,
    /// Corrected UGV positions, metres.
    #[serde(default)]
    pub corrections: Vec<Correction>,
    /// UAV assignments: UAV → UGV to track.
    #[serde(default)]
    pub assign: Vec<Assign>,
    #[serde(default)]
    pub priority: Option<u16>,
    /// How long the intention holds, simulated seconds.
    pub hold_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Correction {
    pub ugv: u16,
    pub pos: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Assign {
    pub uav: u16,
    pub ugv: u16,
}

impl HumanAnswer {
    /// The intention this answer makes of `report`: it applies at once (the report's
    /// time), its corrections observed then, with a 1-σ of `pos_sigma` metres.
    pub fn intention(&self, r: &SituationReport, pos_sigma: f64) -> Result<Intention, String> {
        if !(self.hold_s.is_finite() && self.hold_s > 0.0 && self.hold_s <= 3600.0) {
            return Err(format!(
                "hold_s is {}: it must be in (0, 3600] s",
                self.hold_s
            ));
        }
        let ng = r.ugvs.len();
        let nu = r.uavs.len();
        let [w, h] = r.arena;
        for c in &self.corrections {
            if c.ugv as usize >= ng {
                return Err(format!("a correction names UGV {}, there are {ng}", c.ugv));
            }
            if !(c.pos.iter().all(|v| v.is_finite())
                && (0.0..=w).contains(&c.pos[0])
                && (0.0..=h).contains(&c.pos[1]))
            {
                return Err(format!(
                    "a correction puts UGV {} at {:?}, outside the {w} × {h} m arena",
                    c.ugv, c.pos
                ));
            }
        }
        for a in &self.assign {
            if a.uav as usize >= nu || a.ugv as usize >= ng {
                return Err(format!(
                    "an assignment names UAV {} → UGV {}; there are {nu} UAVs and {ng} UGVs",
                    a.uav, a.ugv
                ));
            }
        }
        if self.priority.is_some_and(|p| p as usize >= ng) {
            return Err(format!(
                "the priority names a UGV beyond the {ng} there are"
            ));
        }
        let i = Intention {
            schema_version: SCHEMA_VERSION,
            actor_id: r.actor_id,
            env: r.env,
            episode: r.episode,
            request: r.request,
            issued: r.t,
            valid_until: r.t + self.hold_s,
            source: Source::Human,
            supplements: self
                .corrections
                .iter()
                .map(|c| Supplement {
                    ugv: c.ugv,
                    pos: Some(c.pos),
                    pos_sigma,
                    vel: None,
                    vel_sigma: 0.0,
                    observed: r.t,
                })
                .collect(),
            priority: self.priority,
            orders: self
                .assign
                .iter()
                .map(|a| UavOrder {
                    uav: a.uav,
                    order: Order::Track { ugv: a.ugv },
                })
                .collect(),
        };
        i.validate().map_err(|e| e.to_string())?;
        Ok(i)
    }
}

/// A request of the followed copy waiting for a person.
#[derive(Debug, Clone)]
pub struct Waiting {
    pub report: SituationReport,
    pub arrived: Instant,
}

/// What the page shows, shared between the service and the HTTP thread.
#[derive(Debug, Default)]
pub struct ConsoleState {
    /// The copy followed: `(actor, env)`; the first to report, unless set.
    pub followed: Option<(u32, u32)>,
    pub latest: Option<SituationReport>,
    /// The UAVs' positions over the last reports, oldest first.
    pub trail: VecDeque<Vec<[f64; 2]>>,
    pub queue: Vec<Waiting>,
    pub answered: u64,
    pub fell_back: u64,
    pub expired: u64,
    /// Answers refused as malformed or for a request not waiting.
    pub refused: u64,
    /// Requests refused for their credentials (token, host, origin, content type) or
    /// turned away over the connection bound.
    pub denied: u64,
}

#[derive(Serialize)]
struct StateView<'a> {
    followed: Option<(u32, u32)>,
    report: Option<&'a SituationReport>,
    trail: &'a VecDeque<Vec<[f64; 2]>>,
    queue: Vec<QueueItem>,
    answered: u64,
    fell_back: u64,
    expired: u64,
    refused: u64,
    denied: u64,
}

#[derive(Serialize)]
struct QueueItem {
    request: u64,
    t: f64,
    waiting_s: f64,
}

impl ConsoleState {
    /// A report of `(actor, env)`: whether the console takes it (it is the followed
    /// copy's). The followed copy's reports also update the view.
    pub fn offer(&mut self, r: &SituationReport) -> bool {
        let copy = (r.actor_id, r.env);
        let followed = *self.followed.get_or_insert(copy);
        if followed != copy {
            return false;
        }
        // A new episode clears the trail and the old episode's queue.
        if self.latest.as_ref().is_some_and(|l| l.episode != r.episode) {
            self.trail.clear();
            self.queue.clear();
        }
        self.trail.push_back(r.uavs.iter().map(|u| u.pos).collect());
        while self.trail.len() > TRAIL {
            self.trail.pop_front();
        }
        self.latest = Some(r.clone());
        // A report sent twice waits once.
        if !self
            .queue
            .iter()
            .any(|w| (w.report.episode, w.report.request) == (r.episode, r.request))
        {
            self.queue.push(Waiting {
                report: r.clone(),
                arrived: Instant::now(),
            });
        }
        true
    }

    /// Takes the requests that waited longer than `timeout` out of the queue.
    pub fn overdue(&mut self, timeout: Duration) -> Vec<SituationReport> {
        let (late, keep): (Vec<Waiting>, Vec<Waiting>) = std::mem::take(&mut self.queue)
            .into_iter()
            .partition(|w| w.arrived.elapsed() > timeout);
        self.queue = keep;
        late.into_iter().map(|w| w.report).collect()
    }

    fn view(&self) -> String {
        let v = StateView {
            followed: self.followed,
            report: self.latest.as_ref(),
            trail: &self.trail,
            queue: self
                .queue
                .iter()
                .map(|w| QueueItem {
                    request: w.report.request,
                    t: w.report.t,
                    waiting_s: w.arrived.elapsed().as_secs_f64(),
                })
                .collect(),
            answered: self.answered,
            fell_back: self.fell_back,
            expired: self.expired,
            refused: self.refused,
            denied: self.denied,
        };
        serde_json::to_string(&v).unwrap_or_else(|_| "{}".into())
    }
}

/// An answer from the page: the report it answers (taken out of the queue) and the
/// intention made of it, checked.
pub type Answered = (SituationReport, Intention);

/// Serves the console on `listener` until `stop` is set, to whoever `access` admits.
/// Answers go to `tx`.
pub fn serve(
    listener: TcpListener,
    state: Arc<Mutex<ConsoleState>>,
    tx: mpsc::Sender<Answered>,
    access: Access,
    stop: usg_bus_schema::session::Shutdown,
) {
    if let Err(e) = listener.set_nonblocking(true) {
        tracing::warn!("console: {e}");
        return;
    }
    let live = Arc::new(AtomicUsize::new(0));
    while !stop.is_set() {
        match listener.accept() {
            Ok((mut s, _)) => {
                if live.load(Ordering::Acquire) >= MAX_CONNECTIONS {
                    state.lock().unwrap_or_else(|p| p.into_inner()).denied += 1;
                    let _ = s.set_nonblocking(false);
                    let _ = s.set_write_timeout(Some(Duration::from_millis(200)));
                    let _ = respond(
                        &mut s,
                        "503 Service Unavailable",
                        "text/plain",
                        "the console serves a few connections at once: try again",
                    );
                    continue;
                }
                live.fetch_add(1, Ordering::AcqRel);
                let (state, tx, access, live) =
                    (state.clone(), tx.clone(), access.clone(), live.clone());
                std::thread::spawn(move || {
                    if let Err(e) = handle(s, &state, &tx, &access) {
                        tracing::debug!("console: {e}");
                    }
                    live.fetch_sub(1, Ordering::AcqRel);
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                tracing::warn!("console: accepting a connection: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

fn respond(s: &mut TcpStream, status: &str, kind: &str, body: &str) -> std::io::Result<()> {
    write!(
        s,
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
}

fn handle(
    mut s: TcpStream,
    state: &Mutex<ConsoleState>,
    tx: &mpsc::Sender<Answered>,
    access: &Access,
) -> std::io::Result<()> {
    s.set_nonblocking(false)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.set_write_timeout(Some(Duration::from_secs(5)))?;
    let mut r = BufReader::new(s.try_clone()?).take(MAX_REQUEST as u64);
    let mut line = String::new();
    if r.read_line(&mut line)? == 0 {
        // Connected and closed without a request (a port probe): nothing to answer.
        return Ok(());
    }
    let mut parts = line.split_whitespace();
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let mut h = Headers::default();
    loop {
        let mut l = String::new();
        if r.read_line(&mut l)? == 0 || l == "\r\n" || l == "\n" {
            if r.limit() == 0 {
                return respond(
                    &mut s,
                    "431 Request Header Fields Too Large",
                    "text/plain",
                    "headers too large",
                );
            }
            break;
        }
        let Some((name, value)) = l.split_once(':') else {
            continue;
        };
        let value = value.trim().to_string();
        match name.trim().to_ascii_lowercase().as_str() {
            "content-length" => h.len = value.parse().unwrap_or(usize::MAX),
            "host" => h.host = Some(value),
            "origin" => h.origin = Some(value),
            "content-type" => h.content_type = Some(value.to_ascii_lowercase()),
            TOKEN_HEADER => h.token = Some(value),
            _ => {}
        }
    }
    let mut r = r.into_inner();
    let lock = || state.lock().unwrap_or_else(|p| p.into_inner());
    if let Err((status, why)) = check(access, method, target, &h) {
        lock().denied += 1;
        return respond(&mut s, status, "text/plain", &why);
    }
    let len = h.len;
    match (method, target.split('?').next().unwrap_or("")) {
        ("GET", "/") => respond(&mut s, "200 OK", "text/html; charset=utf-8", PAGE),
        ("GET", "/state") => {
            let body = lock().view();
            respond(&mut s, "200 OK", "application/json", &body)
        }
        ("POST", "/answer") => {
            if len > MAX_REQUEST {
                return respond(
                    &mut s,
                    "413 Payload Too Large",
                    "text/plain",
                    "body too large",
                );
            }
            let mut body = vec![0u8; len];
            r.read_exact(&mut body)?;
            let a: HumanAnswer = match serde_json::from_slice(&body) {
                Ok(a) => a,
                Err(e) => {
                    lock().refused += 1;
                    return respond(
                        &mut s,
                        "400 Bad Request",
                        "text/plain",
                        &format!("not an answer: {e}"),
                    );
                }
            };
            let mut st = lock();
            let Some(k) = st.queue.iter().position(|w| w.report.request == a.request) else {
                st.refused += 1;
                drop(st);
                return respond(
                    &mut s,
                    "409 Conflict",
                    "text/plain",
                    &format!(
                        "request {} is not waiting (answered, expired or unknown)",
                        a.request
                    ),
                );
            };
            let report = st.queue[k].report.clone();
            let i = match a.intention(&report, 5.0) {
                Ok(i) => i,
                Err(e) => {
                    st.refused += 1;
                    drop(st);
                    return respond(&mut s, "400 Bad Request", "text/plain", &e);
                }
            };
            st.queue.remove(k);
            st.answered += 1;
            drop(st);
            let _ = tx.send((report, i));
            respond(&mut s, "200 OK", "application/json", "{\"ok\":true}")
        }
        _ => respond(&mut s, "404 Not Found", "text/plain", "not found"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_addresses_and_localhost_are_hosts() {
        for ok in [
            "127.0.0.1:8090",
            "127.0.0.1",
            "10.1.2.3:80",
            "localhost:8090",
            "LOCALHOST",
            "[::1]:8090",
            "[::1]",
        ] {
            assert!(host_allowed(ok), "{ok}");
        }
        for bad in [
            "",
            "evil.example.com",
            "evil.example.com:8090",
            "localhost.evil.com:8090",
            "127.0.0.1.nip.io:8090",
            "[::1",
            "[not-v6]:80",
            "[::1]x",
        ] {
            assert!(!host_allowed(bad), "{bad}");
        }
    }

    #[test]
    fn a_token_is_checked_in_full() {
        let a = Access::with_token("abcdefghijklmnop").unwrap();
        assert!(a.admits("abcdefghijklmnop"));
        for wrong in [
            "",
            "abcdefghijklmno",
            "abcdefghijklmnoq",
            "abcdefghijklmnopq",
        ] {
            assert!(!a.admits(wrong), "{wrong}");
        }
        assert!(Access::with_token("short").is_err());
        assert!(Access::with_token("has spaces in it, sixteen+").is_err());
        let r = Access::random().unwrap();
        assert_eq!(r.token().len(), 32);
        assert_ne!(r.token(), Access::random().unwrap().token());
        assert!(
            !format!("{r:?}").contains(r.token()),
            "the token kept out of logs"
        );
    }

    #[test]
    fn credentials_are_checked_host_origin_token_then_type() {
        let a = Access::with_token("abcdefghijklmnop").unwrap();
        let h = |host: &str, origin: Option<&str>, token: Option<&str>, kind: &str| Headers {
            len: 0,
            host: Some(host.into()),
            origin: origin.map(String::from),
            token: token.map(String::from),
            content_type: Some(kind.into()),
        };
        let status = |r: Result<(), (&'static str, String)>| r.err().map(|e| e.0);
        let tok = Some("abcdefghijklmnop");
        let json = "application/json; charset=utf-8";
        assert_eq!(
            status(check(
                &a,
                "POST",
                "/answer",
                &h("127.0.0.1:1", None, tok, json)
            )),
            None
        );
        assert_eq!(
            status(check(
                &a,
                "POST",
                "/answer",
                &h("127.0.0.1:1", Some("http://127.0.0.1:1"), tok, json)
            )),
            None
        );
        assert_eq!(
            status(check(
                &a,
                "GET",
                "/?token=abcdefghijklmnop",
                &h("localhost:1", None, None, "")
            )),
            None
        );
        assert_eq!(
            status(check(
                &a,
                "GET",
                "/?token=abcdefghijklmno",
                &h("localhost:1", None, None, "")
            )),
            Some("401 Unauthorized")
        );
        assert_eq!(
            status(check(
                &a,
                "POST",
                "/answer",
                &h("127.0.0.1:1", Some("http://127.0.0.1:2"), tok, json)
            )),
            Some("403 Forbidden")
        );
        assert_eq!(
            status(check(&a, "POST", "/answer", &h("a.b:1", None, tok, json))),
            Some("403 Forbidden")
        );
        assert_eq!(
            status(check(
                &a,
                "POST",
                "/answer",
                &h("127.0.0.1:1", None, tok, "text/plain")
            )),
            Some("415 Unsupported Media Type")
        );
        assert_eq!(
            status(check(
                &a,
                "POST",
                "/answer",
                &h("127.0.0.1:1", None, None, json)
            )),
            Some("401 Unauthorized")
        );
    }
}
