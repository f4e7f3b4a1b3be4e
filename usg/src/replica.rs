//! An actor's id from the container it runs in: `usg actor --id auto`.
//!
//! `docker compose up --scale actor=N` starts N copies of one service, named
//! `PROJECT-actor-1` … `PROJECT-actor-N` (`PROJECT_actor_K` by Compose v1). The copies get
//! no ordinal in their environment, but the engine's DNS server answers a reverse (PTR)
//! query for a container's address with its name. So a replica finds its address (its
//! host name, which `/etc/hosts` maps to it), asks the resolver of `/etc/resolv.conf` who
//! that address is, and takes id K − 1 from the name's last number. A container restarted
//! in place keeps its name, so it comes back with the same id (and the same seeds).

use anyhow::{Context, Result, bail};
use std::net::{Ipv4Addr, SocketAddr, ToSocketAddrs, UdpSocket};
use std::time::Duration;

/// `--id`: a number, or `auto` (from the container's name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorId {
    Fixed(u32),
    Auto,
}

impl std::str::FromStr for ActorId {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "auto" {
            return Ok(ActorId::Auto);
        }
        s.parse().map(ActorId::Fixed).map_err(|_| {
            format!("`{s}` is neither an actor id (0, 1, …) nor `auto` (from the container's name)")
        })
    }
}

impl ActorId {
    /// The id itself, or the one the container's name gives.
    pub fn resolve(self) -> Result<u32> {
        match self {
            ActorId::Fixed(k) => Ok(k),
            ActorId::Auto => {
                let (ip, name) = container_name().context(
                    "--id auto: this process could not learn its container's name (it works \
                     in a replica of a docker compose service); give --id K",
                )?;
                let k = ordinal(&name).with_context(|| {
                    format!(
                        "--id auto: the container name `{name}` (of {ip}) ends in no replica \
                         number (PROJECT-actor-K); give --id K"
                    )
                })?;
                let id = k - 1;
                tracing::info!("actor id {id} from the container name {name} ({ip})");
                Ok(id)
            }
        }
    }
}

/// The replica number at the end of a container name's first label: `deploy-actor-3`,
/// `deploy_actor_3` and `deploy-actor-3.deploy_default` give 3. None where the label does
/// not end in `-K` or `_K` with K ≥ 1.
pub fn ordinal(name: &str) -> Option<u32> {
    let label = name.split('.').next()?;
    let (head, tail) = label.rsplit_once(['-', '_'])?;
    if head.is_empty() || tail.is_empty() || !tail.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    tail.parse().ok().filter(|&k| k >= 1)
}

/// This container's IPv4 address and the name the resolver gives it.
fn container_name() -> Result<(Ipv4Addr, String)> {
    let host =
        std::fs::read_to_string("/proc/sys/kernel/hostname").context("reading the host name")?;
    let host = host.trim();
    let ip = (host, 0)
        .to_socket_addrs()
        .with_context(|| format!("resolving the host name `{host}`"))?
        .find_map(|a| match a {
            SocketAddr::V4(a) if !a.ip().is_loopback() => Some(*a.ip()),
            _ => None,
        })
        .with_context(|| format!("the host name `{host}` has no IPv4 address off loopback"))?;
    let conf = std::fs::read_to_string("/etc/resolv.conf").context("reading /etc/resolv.conf")?;
    let ns = nameserver(&conf).context("/etc/resolv.conf names no IPv4 nameserver")?;
    let name = reverse_lookup(SocketAddr::from((ns, 53)), ip, Duration::from_secs(2))
        .with_context(|| format!("asking {ns} for the name of {ip}"))?;
    Ok((ip, name))
}

/// The first IPv4 `nameserver` of a resolv.conf.
pub fn nameserver(conf: &str) -> Option<Ipv4Addr> {
    conf.lines().find_map(|l| {
        let mut w = l.split_whitespace();
        (w.next() == Some("nameserver"))
            .then(|| w.next()?.parse().ok())
            .flatten()
    })
}

/// One PTR query over UDP, retried three times within `timeout` each.
fn reverse_lookup(ns: SocketAddr, ip: Ipv4Addr, timeout: Duration) -> Result<String> {
    let sock = UdpSocket::bind("0.0.0.0:0").context("opening a UDP socket")?;
    sock.set_read_timeout(Some(timeout))?;
    let id = (std::process::id() & 0xffff) as u16;
    let query = ptr_query(id, ip);
    let mut buf = [0u8; 1500];
    for _ in 0..3 {
        sock.send_to(&query, ns).context("sending the query")?;
        match sock.recv_from(&mut buf) {
            Ok((n, from)) if from == ns => {
                return ptr_answer(id, &buf[..n]).map_err(anyhow::Error::msg);
            }
            Ok(_) => continue,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => return Err(e).context("reading the answer"),
        }
    }
    bail!("no answer in 3 tries of {timeout:?}")
}

/// A DNS query (RFC 1035) for the PTR record of `ip`: `d.c.b.a.in-addr.arpa`.
pub fn ptr_query(id: u16, ip: Ipv4Addr) -> Vec<u8> {
    let mut q = Vec::with_capacity(48);
    q.extend_from_slice(&id.to_be_bytes());
    // Flags: a standard query, recursion desired; one question.
    q.extend_from_slice(&[0x01, 0x00, 0, 1, 0, 0, 0, 0, 0, 0]);
    let o = ip.octets();
    let labels = [
        o[3].to_string(),
        o[2].to_string(),
        o[1].to_string(),
        o[0].to_string(),
        "in-addr".into(),
        "arpa".into(),
    ];
    for l in &labels {
        q.push(l.len() as u8);
        q.extend_from_slice(l.as_bytes());
    }
    q.push(0);
    // QTYPE PTR (12), QCLASS IN (1).
    q.extend_from_slice(&[0, 12, 0, 1]);
    q
}

/// The name of the first PTR record in the answer to query `id`.
pub fn ptr_answer(id: u16, m: &[u8]) -> Result<String, String> {
    let u16_at = |i: usize| -> Result<u16, String> {
        m.get(i..i + 2)
            .map(|b| u16::from_be_bytes([b[0], b[1]]))
            .ok_or_else(|| format!("the answer ends at byte {i}"))
    };
    if u16_at(0)? != id {
        return Err("the answer is to another query".into());
    }
    let flags = u16_at(2)?;
    if flags & 0x8000 == 0 {
        return Err("the message is not an answer".into());
    }
    match flags & 0x000f {
        0 => {}
        3 => return Err("the resolver knows no name for this address".into()),
        rc => return Err(format!("the resolver answered with error code {rc}")),
    }
    let (qd, an) = (u16_at(4)?, u16_at(6)?);
    let mut i = 12;
    for _ in 0..qd {
        i = read_name(m, i)?.1 + 4;
    }
    for _ in 0..an {
        let (_, at) = read_name(m, i)?;
        let (kind, len) = (u16_at(at)?, u16_at(at + 8)? as usize);
        let data = at + 10;
        if m.len() < data + len {
            return Err("a record runs past the answer's end".into());
        }
        if kind == 12 {
            return Ok(read_name(m, data)?.0);
        }
        i = data + len;
    }
    Err("the answer holds no PTR record".into())
}

/// The domain name at `i` (following compression pointers) and the offset after it.
fn read_name(m: &[u8], mut i: usize) -> Result<(String, usize), String> {
    let mut labels: Vec<String> = Vec::new();
    let mut end = None;
    for _ in 0..128 {
        let len = *m.get(i).ok_or("a name runs past the answer's end")? as usize;
        match len {
            0 => {
                let name = labels.join(".");
                return Ok((name, end.unwrap_or(i + 1)));
            }
            l if l & 0xc0 == 0xc0 => {
                let lo = *m.get(i + 1).ok_or("a name pointer is cut off")? as usize;
                end.get_or_insert(i + 2);
                i = ((l & 0x3f) << 8) | lo;
            }
            l if l < 64 => {
                let b = m
                    .get(i + 1..i + 1 + l)
                    .ok_or("a label runs past the answer's end")?;
                labels.push(String::from_utf8_lossy(b).into_owned());
                i += 1 + l;
            }
            _ => return Err(format!("a label of unknown kind (byte {len:#x})")),
        }
    }
    Err("a name of more than 128 labels or pointers".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_replica_number_ends_the_container_name() {
        assert_eq!(ordinal("deploy-actor-3"), Some(3));
        assert_eq!(ordinal("deploy_actor_12.deploy_default"), Some(12));
        assert_eq!(ordinal("deploy-actor-1.deploy_default."), Some(1));
        assert_eq!(ordinal("deploy-actor-0"), None, "replicas count from 1");
        assert_eq!(ordinal("d72d6a321d3c"), None, "a bare container id");
        assert_eq!(ordinal("actor-x"), None);
        assert_eq!(ordinal("-4"), None);
        assert_eq!(ordinal(""), None);
    }

    #[test]
    fn the_first_ipv4_nameserver_is_asked() {
        let conf = "# docker\nsearch x\nnameserver ::1\nnameserver 127.0.0.11\noptions ndots:0\n";
        assert_eq!(nameserver(conf), Some(Ipv4Addr::new(127, 0, 0, 11)));
        assert_eq!(nameserver("search x\n"), None);
    }

    /// A query as a resolver would answer it: the question echoed, then one PTR record
    /// whose owner is a pointer to the question and whose name ends in a pointer too.
    fn answer(id: u16, ip: Ipv4Addr, rcode: u8) -> Vec<u8> {
        let mut m = ptr_query(id, ip);
        m[2] = 0x81;
        m[3] = 0x80 | rcode;
        m[7] = 1;
        // Owner: pointer to the question's name at 12; TYPE PTR, CLASS IN, TTL 600.
        m.extend_from_slice(&[0xc0, 12, 0, 12, 0, 1, 0, 0, 2, 88]);
        let mut rdata = Vec::new();
        for l in ["deploy_actor_4", "deploy_default"] {
            rdata.push(l.len() as u8);
            rdata.extend_from_slice(l.as_bytes());
        }
        // "…arpa" of the question, by pointer: offset 12 + len of the 4 address labels.
        let arpa = 12
            + ip.octets()
                .iter()
                .map(|o| 1 + o.to_string().len())
                .sum::<usize>()
            + 8;
        rdata.extend_from_slice(&[0xc0, arpa as u8]);
        m.extend_from_slice(&(rdata.len() as u16).to_be_bytes());
        m.extend_from_slice(&rdata);
        m
    }

    #[test]
    fn a_ptr_answer_is_read_through_its_pointers() {
        let ip = Ipv4Addr::new(172, 28, 0, 9);
        let q = ptr_query(7, ip);
        assert_eq!(&q[12..14], &[1, b'9']);
        assert!(q.windows(9).any(|w| w == b"\x07in-addr\x04"));
        let name = ptr_answer(7, &answer(7, ip, 0)).unwrap();
        assert_eq!(name, "deploy_actor_4.deploy_default.arpa");
        assert_eq!(ordinal(&name), Some(4));
    }

    #[test]
    fn bad_answers_say_what_is_wrong_and_never_panic() {
        let ip = Ipv4Addr::new(10, 0, 0, 2);
        let good = answer(9, ip, 0);
        assert!(ptr_answer(8, &good).unwrap_err().contains("another query"));
        assert!(
            ptr_answer(9, &answer(9, ip, 3))
                .unwrap_err()
                .contains("no name")
        );
        // Every truncation of a good answer is an error, not a panic.
        for n in 0..good.len() {
            assert!(ptr_answer(9, &good[..n]).is_err(), "cut at {n}");
        }
        // A pointer loop ends.
        let mut looped = good.clone();
        let at = looped.len() - 2;
        looped[at + 1] = (at) as u8;
        looped[at] = 0xc0 | ((at >> 8) as u8);
        assert!(ptr_answer(9, &looped).is_err());
    }
}
