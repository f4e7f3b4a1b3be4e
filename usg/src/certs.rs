//! `usg certs DIR`: the certificates of a closed bus ([`usg_bus_schema::secure`]).
//!
//! Makes a certificate authority for this bus alone and one certificate per identity, signed
//! by it: `learner`, `commander`, `monitor`, `router` and `actor-0` … `actor-<N-1>`. Each is
//! valid for client and server use (every role both listens and connects in peer mode), for
//! `--days` days from an hour ago (clock skew between machines). The keys are ECDSA P-256,
//! written with mode 0600 in folders of mode 0700.
//!
//! `--run NAME` binds the set to one run: its access rules open `usg/NAME/…` alone and a
//! role started in another run refuses the certificates ([`usg_bus_schema::secure`]).
//!
//! The CA's private key is written only where `--ca-key FILE` asks (never inside the set's
//! folders, which roles read); with it, `--add N` signs N more actor identities into the
//! set later, without a new CA for the roles already running. Running roles read the access
//! rules at start, so they admit the added actors once restarted.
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
use std::path::{Path, PathBuf};
use usg_bus_schema::secure::{self, CA_FILE, MAX_ACTORS, ROLES_FILE, Roles};

/// `usg certs DIR`: the certificates of a closed bus. Copy `ca.pem`, `roles.json` and a
/// process's own `<name>.pem` and `<name>.key` to the machine that runs it.
#[derive(clap::Args, Clone, Debug)]
pub struct CertsArgs {
    /// Directory to write them to.
    pub dir: PathBuf,
    /// Actor identities to make: actor-0 … actor-<N-1>.
    #[arg(long, default_value_t = 16)]
    pub actors: u32,
    /// Days the certificates stay valid.
    #[arg(long, default_value_t = 365)]
    pub days: u32,
    /// More subject names (DNS names or IP addresses) for every certificate, beside
    /// localhost and 127.0.0.1 (repeatable; host names are not checked by the roles).
    #[arg(long)]
    pub host: Vec<String>,
    /// Replace the certificates already in DIR.
    #[arg(long, conflicts_with = "if_missing")]
    pub force: bool,
    /// Where DIR holds a set already, leave it and succeed (a cluster's one-shot
    /// certificate service runs on every `up`).
    #[arg(long)]
    pub if_missing: bool,
    /// One folder per role (DIR/router, learner, commander, monitor, actors), each
    /// with ca.pem, roles.json and only that role's certificates and keys: what one
    /// container of the role mounts.
    #[arg(long)]
    pub split: bool,
    /// Bind the set to one run: the access rules open only `usg/NAME/…`, and a role
    /// started with another --run refuses these certificates. Without it the set serves
    /// every run under its CA.
    #[arg(long, value_name = "NAME")]
    pub run: Option<String>,
    /// Keep the CA's private key in FILE (mode 0600; its folder made with mode 0700), so
    /// that `--add` can sign more actors later. Never inside DIR. Without it the CA key
    /// is never written.
    #[arg(long, value_name = "FILE")]
    pub ca_key: Option<PathBuf>,
    /// Add N actor identities to the set in DIR, numbered on from its last, signed with
    /// the CA key of --ca-key; roles.json grows in every folder of the set. Running roles
    /// admit the new actors once restarted (they read the access rules at start).
    #[arg(long, value_name = "N", requires = "ca_key",
          conflicts_with_all = ["force", "if_missing", "run", "split"])]
    pub add: Option<u32>,
}

/// Runs `usg certs`: makes a set, or adds actors to one; prints what it made as JSON.
pub fn run(a: &CertsArgs) -> Result<()> {
    let m = match a.add {
        Some(n) => {
            let key = a.ca_key.as_deref().context("--add needs --ca-key FILE")?;
            add(&a.dir, n, key, a.days, &a.host)?
        }
        None => make(&Options {
            dir: &a.dir,
            actors: a.actors,
            days: a.days,
            hosts: &a.host,
            layout: if a.split { Layout::Split } else { Layout::Flat },
            existing: match (a.force, a.if_missing) {
                (true, _) => Existing::Replace,
                (_, true) => Existing::Keep,
                _ => Existing::Refuse,
            },
            run: a.run.as_deref(),
            ca_key: a.ca_key.as_deref(),
        })?,
    };
    let run = m
        .run
        .as_deref()
        .map_or("every run".to_string(), |r| format!("run `{r}`"));
    if !m.made {
        eprintln!(
            "certs: {} holds them already; nothing changed",
            m.dir.display()
        );
    } else if a.add.is_some() {
        eprintln!(
            "certs: added {} to {} ({run}, valid {} days); restart running roles to admit them",
            m.identities.join(", "),
            m.dir.display(),
            m.valid_days
        );
    } else if a.split {
        eprintln!(
            "certs: {} identities in {}/{{{}}} for {run} (valid {} days): mount each folder \
             into its role's containers only",
            m.identities.len(),
            m.dir.display(),
            FOLDERS.join(","),
            m.valid_days
        );
    } else {
        eprintln!(
            "certs: {} identities in {} for {run} (valid {} days): {} … ; copy ca.pem, \
             roles.json and a process's own NAME.pem and NAME.key to its machine",
            m.identities.len(),
            m.dir.display(),
            m.valid_days,
            m.identities[..m.identities.len().min(5)].join(", ")
        );
    }
    println!("{}", serde_json::to_string(&m)?);
    Ok(())
}

/// What `usg certs` made.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Made {
    pub dir: PathBuf,
    /// The identities made (with `--add`: the added ones).
    pub identities: Vec<String>,
    pub valid_days: u32,
    /// False where `--if-missing` found a set there and left it as it was.
    pub made: bool,
    /// The run the set is bound to, if any.
    pub run: Option<String>,
}

/// What [`make`] makes.
pub struct Options<'a> {
    pub dir: &'a Path,
    pub actors: u32,
    pub days: u32,
    /// Extra subject names beside `localhost` and `127.0.0.1`.
    pub hosts: &'a [String],
    pub layout: Layout,
    pub existing: Existing,
    /// The run the set is bound to.
    pub run: Option<&'a str>,
    /// Where to keep the CA's private key, if anywhere.
    pub ca_key: Option<&'a Path>,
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
    // An existing file keeps its mode through `open`: set it again.
    #[cfg(unix)]
    if private {
        use std::os::unix::fs::PermissionsExt;
        f.set_permissions(std::fs::Permissions::from_mode(0o600))
            .with_context(|| format!("making {} private (0600)", path.display()))?;
    }
    f.write_all(text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Creates `dir` (and its parents) and gives it mode 0700; a folder this process may not
/// change (a mounted volume's root) is left as it is, with a warning.
fn private_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if let Err(e) = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700)) {
            tracing::warn!("{} left with its mode (not 0700): {e}", dir.display());
        }
    }
    Ok(())
}

/// Signs identity `name`'s certificate with `issuer` and writes it and its key to `home`.
fn issue(
    name: &str,
    hosts: &[String],
    days: u32,
    issuer: &Issuer<'_, KeyPair>,
    home: &Path,
) -> Result<()> {
    let mut sans = vec![name.to_string(), "localhost".into(), "127.0.0.1".into()];
    sans.extend(hosts.iter().cloned());
    let mut p = CertificateParams::new(sans)
        .with_context(|| format!("the subject names of {name} ({hosts:?})"))?;
    p.distinguished_name.push(DnType::CommonName, name);
    p.is_ca = IsCa::ExplicitNoCa;
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    p.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    validity(&mut p, days);
    let key = KeyPair::generate().with_context(|| format!("making {name}'s key"))?;
    let cert = p
        .signed_by(&key, issuer)
        .with_context(|| format!("signing {name}"))?;
    let (cert_file, key_file) = secure::identity_files(home, name);
    write(&key_file, &key.serialize_pem(), true)?;
    write(&cert_file, &cert.pem(), false)
}

/// Refuses a CA key file inside one of the set's folders (every role reads those).
fn outside(key: &Path, homes: &[PathBuf]) -> Result<()> {
    // Folders that do not exist yet are compared as absolute paths.
    let resolved = |p: &Path| {
        std::fs::canonicalize(p)
            .or_else(|_| std::path::absolute(p))
            .unwrap_or_else(|_| p.to_path_buf())
    };
    let parent = match key.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let at = resolved(&parent);
    for h in homes {
        let h = resolved(h);
        if at.starts_with(&h) {
            bail!(
                "--ca-key {}: inside {}, which the roles read; keep the CA key apart from the set",
                key.display(),
                h.display()
            );
        }
    }
    Ok(())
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

/// Makes the CA and every identity's certificate and key in `o.dir` (laid out as
/// `o.layout`), with `o.hosts` as extra subject names beside `localhost` and `127.0.0.1`.
pub fn make(o: &Options) -> Result<Made> {
    let (dir, days) = (o.dir, o.days);
    if o.actors > MAX_ACTORS {
        bail!("--actors {}: at most {MAX_ACTORS}", o.actors);
    }
    if days == 0 {
        bail!("--days must be at least 1");
    }
    if let Some(run) = o.run {
        usg_bus_schema::Keys::new(run).map_err(|e| anyhow::anyhow!("--run {run}: {e}"))?;
    }
    let names = secure::identities(o.actors);
    let home = |name: &str| match o.layout {
        Layout::Flat => dir.to_path_buf(),
        Layout::Split => dir.join(folder(name)),
    };
    let homes: Vec<PathBuf> = match o.layout {
        Layout::Flat => vec![dir.to_path_buf()],
        Layout::Split => FOLDERS.iter().map(|f| dir.join(f)).collect(),
    };
    let made = |made| Made {
        dir: dir.to_path_buf(),
        identities: names.clone(),
        valid_days: days,
        made,
        run: o.run.map(str::to_string),
    };
    if let Some(h) = homes.iter().find(|h| h.join(CA_FILE).exists()) {
        match o.existing {
            Existing::Replace => {}
            Existing::Keep => {
                tracing::info!("{} holds a CA already: left as it is", h.display());
                return Ok(made(false));
            }
            Existing::Refuse => bail!(
                "{} holds a CA already; its certificates would stop working with a new one \
                 (use --force to replace them, or another directory)",
                h.display()
            ),
        }
    }
    if let Some(k) = o.ca_key {
        outside(k, &homes)?;
    }
    for h in &homes {
        private_dir(h)?;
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
    if let Some(k) = o.ca_key {
        if let Some(p) = k
            .parent()
            .filter(|p| !p.as_os_str().is_empty() && !p.exists())
        {
            private_dir(p)?;
        }
        write(k, &ca_key.serialize_pem(), true)?;
    }
    let ca_cert = ca.self_signed(&ca_key).context("signing the CA")?;
    let issuer = Issuer::new(ca, ca_key);
    for name in &names {
        issue(name, o.hosts, days, &issuer, &home(name))?;
    }
    let roles = Roles {
        actors: o.actors,
        run: o.run.map(str::to_string),
    };
    for h in &homes {
        write(&h.join(CA_FILE), &ca_cert.pem(), false)?;
        write(
            &h.join(ROLES_FILE),
            &serde_json::to_string_pretty(&roles)?,
            false,
        )?;
    }
    Ok(made(true))
}

/// Adds `count` actor identities to the set in `dir` (either layout), numbered on from its
/// roles file's count, signed with the CA key in `ca_key`; every roles file of the set
/// then counts them.
pub fn add(dir: &Path, count: u32, ca_key: &Path, days: u32, hosts: &[String]) -> Result<Made> {
    if count == 0 || days == 0 {
        bail!("--add and --days must be at least 1");
    }
    let (homes, actors_home) = if dir.join(ACTORS).join(CA_FILE).is_file() {
        let homes: Vec<PathBuf> = FOLDERS.iter().map(|f| dir.join(f)).collect();
        (homes, dir.join(ACTORS))
    } else if dir.join(CA_FILE).is_file() {
        (vec![dir.to_path_buf()], dir.to_path_buf())
    } else {
        bail!(
            "--add: {} holds no set of `usg certs` (no ca.pem)",
            dir.display()
        );
    };
    outside(ca_key, &homes)?;
    let roles_file = actors_home.join(ROLES_FILE);
    let mut roles = Roles::read(&actors_home).map_err(|e| anyhow::anyhow!("--add: {e}"))?;
    let total = roles.actors.checked_add(count).filter(|t| *t <= MAX_ACTORS);
    let Some(total) = total else {
        bail!(
            "--add {count} to {} actors: at most {MAX_ACTORS}",
            roles.actors
        );
    };
    let ca_file = actors_home.join(CA_FILE);
    let ca_pem = std::fs::read_to_string(&ca_file)
        .with_context(|| format!("reading {}", ca_file.display()))?;
    let key_pem = std::fs::read_to_string(ca_key)
        .with_context(|| format!("reading the CA key {}", ca_key.display()))?;
    let key = KeyPair::from_pem(&key_pem)
        .with_context(|| format!("{} is not a private key", ca_key.display()))?;
    let ca = secure::certificate(ca_pem.as_bytes())
        .map_err(|e| anyhow::anyhow!("{}: {e}", ca_file.display()))?;
    if ca.public_key != key.public_key_raw() {
        bail!(
            "--ca-key {} is not the key of {}",
            ca_key.display(),
            ca_file.display()
        );
    }
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, key)
        .with_context(|| format!("{} as a CA", ca_file.display()))?;
    let names: Vec<String> = (roles.actors..total).map(secure::actor_name).collect();
    for name in &names {
        let (cert, _) = secure::identity_files(&actors_home, name);
        if cert.exists() {
            bail!(
                "--add: {} exists already, beyond the {} actors of {}",
                cert.display(),
                roles.actors,
                roles_file.display()
            );
        }
    }
    for name in &names {
        issue(name, hosts, days, &issuer, &actors_home)?;
    }
    roles.actors = total;
    for h in &homes {
        write(
            &h.join(ROLES_FILE),
            &serde_json::to_string_pretty(&roles)?,
            false,
        )?;
    }
    Ok(Made {
        dir: dir.to_path_buf(),
        identities: names,
        valid_days: days,
        made: true,
        run: roles.run,
    })
}
