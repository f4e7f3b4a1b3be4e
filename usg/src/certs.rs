//! `usg certs DIR`: the certificates of a closed bus ([`usg_bus_schema::secure`]).
//!
//! Makes a certificate authority for this bus alone and one certificate per identity, signed
//! by it: `learner`, `commander`, `monitor`, `router` and `actor-0` … `actor-<N-1>`. Each is
//! valid for client and server use (every role both listens and connects in peer mode), for
//! `--days` days from an hour ago (clock skew between machines). The CA's private key is
//! never written: to add identities, make a new directory and hand it out again. The keys
//! are ECDSA P-256, written with mode 0600.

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
}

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

/// Makes the CA and every identity's certificate and key in `dir`, with `hosts` as extra
/// subject names (DNS names or IP addresses) beside `localhost` and `127.0.0.1`. Refuses to
/// replace an existing CA unless `force`.
pub fn make(dir: &Path, actors: u32, days: u32, hosts: &[String], force: bool) -> Result<Made> {
    if actors > MAX_ACTORS {
        bail!("--actors {actors}: at most {MAX_ACTORS}");
    }
    if days == 0 {
        bail!("--days must be at least 1");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    if dir.join(CA_FILE).exists() && !force {
        bail!(
            "{} holds a CA already; its certificates would stop working with a new one \
             (use --force to replace them, or another directory)",
            dir.display()
        );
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
    let names = secure::identities(actors);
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
        let (cert_file, key_file) = secure::identity_files(dir, name);
        write(&key_file, &key.serialize_pem(), true)?;
        write(&cert_file, &cert.pem(), false)?;
    }
    write(&dir.join(CA_FILE), &ca_cert.pem(), false)?;
    write(
        &dir.join(ROLES_FILE),
        &serde_json::to_string_pretty(&Roles { actors })?,
        false,
    )?;
    Ok(Made {
        dir: dir.to_path_buf(),
        identities: names,
        valid_days: days,
    })
}
