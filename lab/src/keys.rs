//! `lab keys`: a development CA and one TLS certificate per node for secure
//! mode (`lab run --secure <dir>`, `docs/security.md`).
//!
//! The directory gets `ca.pem` and `ca-key.pem` (a fresh self-signed CA)
//! and, per node, `<node>.pem` (common name = the node name, SAN
//! `localhost` and `127.0.0.1`, usable to serve and to connect) and
//! `<node>-key.pem`. Private keys are written mode 0600. File names are
//! `bus::secure::KeyDir`'s, the ones every node looks for.

use crate::resolve::{experiment_dirs, plant_node};
use crate::run::{LAB, LEARNER, RECORDER, RUNNER};
use bus::secure::KeyDir;
use bus::NodeName;
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose, SanType,
};
use std::io::Write;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why keys could not be made.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum KeysError {
    /// A file exists and `--force` was not given.
    #[error("{} exists; refusing to overwrite it (give --force to replace every key in {})", file.display(), dir.display())]
    Exists {
        /// The existing file.
        file: PathBuf,
        /// The key directory.
        dir: PathBuf,
    },
    /// A file or directory could not be written.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A certificate could not be made.
    #[error("making the certificate of {what}: {source}")]
    Cert {
        /// `the CA` or the node.
        what: String,
        /// rcgen's error.
        #[source]
        source: rcgen::Error,
    },
}

/// The nodes `lab keys` makes certificates for by default: the learner,
/// the runner, the recorder, `lab` (the embedded router) and the plant of
/// every experiment in the first `experiments/` directory found (an
/// experiment that does not parse is skipped with a warning).
pub fn default_nodes() -> Vec<NodeName> {
    let mut names: Vec<String> = [LEARNER, RUNNER, RECORDER, LAB].map(str::to_owned).to_vec();
    if let Some(dir) = experiment_dirs().into_iter().find(|d| d.is_dir()) {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        for file in files {
            let node = learner::Experiment::load(&file)
                .map_err(|e| e.to_string())
                .and_then(|exp| plant_node(&exp.plant.binary).map_err(|e| e.to_string()));
            match node {
                Ok(node) => names.push(node),
                Err(e) => {
                    tracing::warn!(file = %file.display(), reason = %e, "skipping the experiment's plant")
                }
            }
        }
    }
    let mut nodes: Vec<NodeName> = names.iter().filter_map(|n| NodeName::new(n).ok()).collect();
    nodes.sort();
    nodes.dedup();
    nodes
}

fn io(context: String) -> impl FnOnce(std::io::Error) -> KeysError {
    move |source| KeysError::Io { context, source }
}

fn cert_err(what: &str) -> impl FnOnce(rcgen::Error) -> KeysError + '_ {
    move |source| KeysError::Cert {
        what: what.to_owned(),
        source,
    }
}

/// Writes `text` to `path`, mode 0600 if `secret`.
fn write_file(path: &Path, text: &str, secret: bool) -> Result<(), KeysError> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    if secret {
        options.mode(0o600);
    }
    let mut file = options
        .open(path)
        .map_err(io(format!("writing {}", path.display())))?;
    if secret {
        // An existing file keeps its mode on open: set it.
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(std::fs::Permissions::from_mode(0o600))
            .map_err(io(format!("making {} private", path.display())))?;
    }
    file.write_all(text.as_bytes())
        .map_err(io(format!("writing {}", path.display())))
}

/// Makes a fresh CA and one certificate per node of `nodes` in `dir`
/// (created if missing); refuses to overwrite any file unless `force`.
/// Returns the files written.
pub fn make_keys(dir: &Path, nodes: &[NodeName], force: bool) -> Result<Vec<PathBuf>, KeysError> {
    let kd = KeyDir::new(dir);
    let mut files = vec![(kd.ca(), false), (kd.ca_key(), true)];
    for node in nodes {
        files.push((kd.cert(node.as_str()), false));
        files.push((kd.key(node.as_str()), true));
    }
    if !force {
        if let Some((file, _)) = files.iter().find(|(f, _)| f.exists()) {
            return Err(KeysError::Exists {
                file: file.clone(),
                dir: dir.to_owned(),
            });
        }
    }
    std::fs::create_dir_all(dir).map_err(io(format!("creating {}", dir.display())))?;

    let ca_key = KeyPair::generate().map_err(cert_err("the CA"))?;
    let mut ca_params = CertificateParams::default();
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, "PILCO Lab development CA");
    ca_params.distinguished_name = dn;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca = ca_params.self_signed(&ca_key).map_err(cert_err("the CA"))?;
    let mut texts = vec![ca.pem(), ca_key.serialize_pem()];

    for node in nodes {
        let what = node.as_str();
        let mut params =
            CertificateParams::new(vec!["localhost".to_owned()]).map_err(cert_err(what))?;
        params
            .subject_alt_names
            .push(SanType::IpAddress(std::net::Ipv4Addr::LOCALHOST.into()));
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, what);
        params.distinguished_name = dn;
        params.key_usages = vec![
            KeyUsagePurpose::DigitalSignature,
            KeyUsagePurpose::KeyEncipherment,
        ];
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let key = KeyPair::generate().map_err(cert_err(what))?;
        let cert = params
            .signed_by(&key, &ca, &ca_key)
            .map_err(cert_err(what))?;
        texts.push(cert.pem());
        texts.push(key.serialize_pem());
    }
    for ((path, secret), text) in files.iter().zip(&texts) {
        write_file(path, text, *secret)?;
    }
    Ok(files.into_iter().map(|(f, _)| f).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;
    use x509_parser::prelude::{FromDer, X509Certificate};

    fn der(pem_text: &str) -> Vec<u8> {
        let (_, pem) = x509_parser::pem::parse_x509_pem(pem_text.as_bytes()).unwrap();
        pem.contents
    }

    #[test]
    fn keys_chain_to_the_ca_with_one_common_name_per_node() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("keys");
        let nodes: Vec<NodeName> = ["learner", "valve"]
            .iter()
            .map(|n| NodeName::new(n).unwrap())
            .collect();
        let written = make_keys(&dir, &nodes, false).unwrap();
        assert_eq!(written.len(), 6);
        let kd = KeyDir::new(&dir);
        let ca_der = der(&std::fs::read_to_string(kd.ca()).unwrap());
        let (_, ca) = X509Certificate::from_der(&ca_der).unwrap();
        assert!(ca.is_ca());
        for node in &nodes {
            let cert_der = der(&std::fs::read_to_string(kd.cert(node.as_str())).unwrap());
            let (_, cert) = X509Certificate::from_der(&cert_der).unwrap();
            let cn: Vec<&str> = cert
                .subject()
                .iter_common_name()
                .map(|c| c.as_str().unwrap())
                .collect();
            assert_eq!(cn, [node.as_str()]);
            assert_eq!(cert.issuer(), ca.subject());
            cert.verify_signature(Some(ca.public_key())).unwrap();
            // Not signed by itself: the chain is to the CA.
            assert!(cert.verify_signature(None).is_err());
            let mode = std::fs::metadata(kd.key(node.as_str()))
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600, "{node}");
        }
        let mode = std::fs::metadata(kd.ca_key()).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600);

        // A second CA signs nothing of the first.
        let other = tmp.path().join("other");
        make_keys(&other, &nodes[..1], false).unwrap();
        let other_der = der(&std::fs::read_to_string(KeyDir::new(&other).ca()).unwrap());
        let (_, other_ca) = X509Certificate::from_der(&other_der).unwrap();
        let cert_der = der(&std::fs::read_to_string(kd.cert("learner")).unwrap());
        let (_, cert) = X509Certificate::from_der(&cert_der).unwrap();
        assert!(cert.verify_signature(Some(other_ca.public_key())).is_err());

        // No overwriting without force.
        let err = make_keys(&dir, &nodes, false).unwrap_err().to_string();
        assert!(err.contains("ca.pem") && err.contains("--force"), "{err}");
        make_keys(&dir, &nodes, true).unwrap();
        let again = der(&std::fs::read_to_string(kd.ca()).unwrap());
        assert_ne!(again, ca_der, "--force makes a fresh CA");
    }

    #[test]
    fn default_nodes_include_the_repository_plants() {
        let names: Vec<String> = default_nodes().iter().map(|n| n.to_string()).collect();
        for n in ["learner", "policy-runner", "recorder", "lab", "sim-valve"] {
            assert!(names.contains(&n.to_owned()), "{n}: {names:?}");
        }
    }
}
