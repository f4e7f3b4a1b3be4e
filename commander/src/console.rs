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

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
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
    pub refused: u64,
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
        };
        serde_json::to_string(&v).unwrap_or_else(|_| "{}".into())
    }
}

/// An answer from the page: the report it answers (taken out of the queue) and the
/// intention made of it, checked.
pub type Answered = (SituationReport, Intention);

/// Serves the console on `listener` until `stop` is set. Answers go to `tx`.
pub fn serve(
    listener: TcpListener,
    state: Arc<Mutex<ConsoleState>>,
    tx: mpsc::Sender<Answered>,
    stop: usg_bus_schema::session::Shutdown,
) {
    if let Err(e) = listener.set_nonblocking(true) {
        tracing::warn!("console: {e}");
        return;
    }
    while !stop.is_set() {
        match listener.accept() {
            Ok((s, _)) => {
                let (state, tx) = (state.clone(), tx.clone());
                std::thread::spawn(move || {
                    if let Err(e) = handle(s, &state, &tx) {
                        tracing::debug!("console: {e}");
                    }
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
) -> std::io::Result<()> {
    s.set_nonblocking(false)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    let mut r = BufReader::new(s.try_clone()?);
    let mut line = String::new();
    r.read_line(&mut line)?;
    let mut parts = line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let mut len = 0usize;
    let mut head = 0usize;
    loop {
        let mut h = String::new();
        if r.read_line(&mut h)? == 0 || h == "\r\n" || h == "\n" {
            break;
        }
        head += h.len();
        if head > MAX_REQUEST {
            return respond(
                &mut s,
                "431 Request Header Fields Too Large",
                "text/plain",
                "headers too large",
            );
        }
        if let Some(v) = h.to_ascii_lowercase().strip_prefix("content-length:") {
            len = v.trim().parse().unwrap_or(usize::MAX);
        }
    }
    let lock = || state.lock().unwrap_or_else(|p| p.into_inner());
    match (method, path.split('?').next().unwrap_or("")) {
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
