//! `usg certs DIR`: the certificates of a closed bus ([`usg_bus_schema::secure`]).
//!
//! Makes a certificate authority for this bus alone and one certificate per identity, signed
//! by it: `learner`, `commander`, `monitor`, `router` and `actor-0` … `actor-<N-1>`. Each is
//! valid for client and server use (every role both listens and connects in peer mode), for
//! `--days` days from an hour ago (clock skew between machines). The CA's private key is
//! never written: to add identities, make a new directory and hand it out again. The keys
//! are ECDSA P-256, written with mode 0600.
//!
//! [`Layout::Split`] writes one folder per role instead (`router/`, `learner/`,
//! `commander/`, `monitor/`, `actors/`), each with `ca.pem`, `roles.json` and only that
//! role's certificates and keys: what a container of that role mounts, so that no
//! container holds another role's key (the actors' folder holds every actor's).

use anyhow::{Context, Result, bail};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::Path;
use usg_bus_schema::secure::{self, CA_FILE, MAX_ACTORS, ROLES_FILE, Roles};

/// What `usg certs` made.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Made {
    pub dir: std::path::PathBuf,
    pub identities: Vec<String>,
    pub valid_days: u32,
    /// False where `--if-missing` found a set there and left it as it was.
    pub made: bool,
}

/// Where the files go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Every file in DIR.
    Flat,
    /// DIR/<role folder>/ per role ([`folder`]), each with the CA certificate and roles.json.
    Split,
}

/// The split layout's folder of every actor identity.
const ACTORS: &str = "actors";

/// The folder of an identity in the split layout: its role, [`ACTORS`] for every actor.
pub fn folder(name: &str) -> &str {
    if name.starts_with("actor-") {
        ACTORS
    } else {
        name
    }
}

/// The role folders of the split layout.
pub const FOLDERS: [&str; 5] = [
    secure::ROUTER,
    secure::LEARNER,
    secure::COMMANDER,
    secure::MONITOR,
    ACTORS,
];

fn validity(p: &mut CertificateParams, days: u32) {
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::hours(1);
    p.not_after = now + time::Duration::days(days as i64);
}

fn write(path: &Path, text: &str, private: bool) -> Result<()> {
    use std::io::Write;
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if private {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    let _ = private;
    let mut f = o
        .open(path)
        .with_context(|| format!("writing {}", path.display()))?;
    f.write_all(text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// What to do where `dir` holds a set already.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Existing {
    /// Refuse (the default).
    Refuse,
    /// Replace it (`--force`).
    Replace,
    /// Leave it and succeed (`--if-missing`: a cluster's one-shot service on every `up`).
    Keep,
}

/// Makes the CA and every identity's certificate and key in `dir` (laid out as `layout`),
/// with `hosts` as extra subject names (DNS names or IP addresses) beside `localhost` and
/// `127.0.0.1`.
pub fn make(
    dir: &Path,
    actors: u32,
    days: u32,
    hosts: &[String],
    layout: Layout,
    existing: Existing,
) -> Result<Made> {
    if actors > MAX_ACTORS {
        bail!("--actors {actors}: at most {MAX_ACTORS}");
    }
    if days == 0 {
        bail!("--days must be at least 1");
    }
    let names = secure::identities(actors);
    let home = |name: &str| match layout {
        Layout::Flat => dir.to_path_buf(),
        Layout::Split => dir.join(folder(name)),
    };
    let homes: Vec<std::path::PathBuf> = match layout {
        Layout::Flat => vec![dir.to_path_buf()],
        Layout::Split => FOLDERS.iter().map(|f| dir.join(f)).collect(),
    };
    if let Some(h) = homes.iter().find(|h| h.join(CA_FILE).exists()) {
        match existing {
            Existing::Replace => {}
            Existing::Keep => {
                tracing::info!("{} holds a CA already: left as it is", h.display());
                return Ok(Made {
                    dir: dir.to_path_buf(),
                    identities: names,
                    valid_days: days,
                    made: false,
                });
            }
            Existing::Refuse => bail!(
                "{} holds a CA already; its certificates would stop working with a new one \
                 (use --force to replace them, or another directory)",
                h.display()
            ),
        }
    }
    for h in &homes {
        std::fs::create_dir_all(h).with_context(|| format!("creating {}", h.display()))?;
    }
    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.distinguished_name
        .push(DnType::CommonName, "usg closed bus CA");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    validity(&mut ca, days);
    let ca_key = KeyPair::generate().context("making the CA's key")?;
    let ca_cert = ca.self_signed(&ca_key).context("signing the CA")?;
    let issuer = Issuer::new(ca, ca_key);
    for name in &names {
        let mut sans = vec![name.clone(), "localhost".into(), "127.0.0.1".into()];
        sans.extend(hosts.iter().cloned());
        let mut p = CertificateParams::new(sans)
            .with_context(|| format!("the subject names of {name} ({hosts:?})"))?;
        p.distinguished_name.push(DnType::CommonName, name.as_str());
        p.is_ca = IsCa::ExplicitNoCa;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        validity(&mut p, days);
        let key = KeyPair::generate().with_context(|| format!("making {name}'s key"))?;
        let cert = p
            .signed_by(&key, &issuer)
            .with_context(|| format!("signing {name}"))?;
        let (cert_file, key_file) = secure::identity_files(&home(name), name);
        write(&key_file, &key.serialize_pem(), true)?;
        write(&cert_file, &cert.pem(), false)?;
    }
    for h in &homes {
        write(&h.join(CA_FILE), &ca_cert.pem(), false)?;
        write(
            &h.join(ROLES_FILE),
            &serde_json::to_string_pretty(&Roles { actors })?,
            false,
        )?;
    }
    Ok(Made {
        dir: dir.to_path_buf(),
        identities: names,
        valid_days: days,
        made: true,
    })
}
