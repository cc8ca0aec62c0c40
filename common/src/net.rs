//! The network layer both binaries share: the rig's certificate authority and
//! its files, QUIC endpoints with mutual TLS 1.3, and framed messages on QUIC
//! streams (the framing of [`crate::wire`]).
//!
//! Security rules kept here, so neither side can forget one: only certificates
//! the rig CA signed are accepted, in both directions; TLS 1.3 only; private key
//! files must not be readable by anyone but their owner; an agent's name is
//! proved by its certificate (DNS subject name), never taken from its word.

use crate::wire::{self, WireError};
use quinn::crypto::rustls::{QuicClientConfig, QuicServerConfig};
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose,
};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
use serde::{de::DeserializeOwned, Serialize};
use std::io::Write;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// ALPN of the rig protocol.
pub const ALPN: &[u8] = b"dual-photography/1";
/// The name in the coordinator's certificate that agents verify by default.
pub const COORDINATOR_NAME: &str = "coordinator";

/// A PKI or TLS problem, naming the file or the peer.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct NetError(pub String);

fn err(s: impl Into<String>) -> NetError {
    NetError(s.into())
}

/// The files of a rig's PKI directory.
#[derive(Clone, Debug)]
pub struct RigPki {
    pub dir: PathBuf,
}

impl RigPki {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        RigPki { dir: dir.into() }
    }
    pub fn ca_cert(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }
    pub fn ca_key(&self) -> PathBuf {
        self.dir.join("ca.key")
    }
    pub fn coordinator_cert(&self) -> PathBuf {
        self.dir.join("coordinator.pem")
    }
    pub fn coordinator_key(&self) -> PathBuf {
        self.dir.join("coordinator.key")
    }
    pub fn agent_cert(&self, name: &str) -> PathBuf {
        self.dir.join("agents").join(format!("{name}.pem"))
    }
    pub fn agent_key(&self, name: &str) -> PathBuf {
        self.dir.join("agents").join(format!("{name}.key"))
    }

    /// Creates the CA and the coordinator's certificate (valid for
    /// [`COORDINATOR_NAME`], `localhost` and `extra_names`). Refuses to overwrite
    /// an existing CA.
    pub fn init(&self, extra_names: &[String]) -> Result<(), NetError> {
        if self.ca_key().exists() {
            return Err(err(format!(
                "{} exists: this directory already holds a rig CA (remove it to start over)",
                self.ca_key().display()
            )));
        }
        std::fs::create_dir_all(self.dir.join("agents"))
            .map_err(|e| err(format!("{}: {e}", self.dir.display())))?;
        let ca_key = KeyPair::generate().map_err(|e| err(format!("CA key: {e}")))?;
        let ca = ca_params()
            .self_signed(&ca_key)
            .map_err(|e| err(format!("CA certificate: {e}")))?;
        write_file(&self.ca_cert(), ca.pem().as_bytes(), 0o644)?;
        write_file(&self.ca_key(), ca_key.serialize_pem().as_bytes(), 0o600)?;
        let mut names = vec![COORDINATOR_NAME.to_string(), "localhost".to_string()];
        names.extend(extra_names.iter().cloned());
        self.issue(
            &names,
            ExtendedKeyUsagePurpose::ServerAuth,
            &self.coordinator_cert(),
            &self.coordinator_key(),
        )
    }

    /// Issues an agent's certificate and key (files 0600) signed by the rig CA.
    pub fn issue_agent(&self, name: &str) -> Result<(PathBuf, PathBuf), NetError> {
        check_agent_name(name)?;
        let (cert, key) = (self.agent_cert(name), self.agent_key(name));
        if cert.exists() {
            return Err(err(format!(
                "{} exists: agent {name} already has a certificate",
                cert.display()
            )));
        }
        std::fs::create_dir_all(self.dir.join("agents"))
            .map_err(|e| err(format!("{}: {e}", self.dir.display())))?;
        self.issue(
            &[name.to_string()],
            ExtendedKeyUsagePurpose::ClientAuth,
            &cert,
            &key,
        )?;
        Ok((cert, key))
    }

    fn issue(
        &self,
        names: &[String],
        usage: ExtendedKeyUsagePurpose,
        cert_path: &Path,
        key_path: &Path,
    ) -> Result<(), NetError> {
        let ca_key_pem = read_key_file(&self.ca_key())?;
        let ca_key = KeyPair::from_pem(&ca_key_pem)
            .map_err(|e| err(format!("{}: {e}", self.ca_key().display())))?;
        let issuer = Issuer::new(ca_params(), ca_key);
        let mut params =
            CertificateParams::new(names.to_vec()).map_err(|e| err(format!("{names:?}: {e}")))?;
        params.distinguished_name = DistinguishedName::new();
        params
            .distinguished_name
            .push(DnType::CommonName, names[0].as_str());
        params.extended_key_usages = vec![usage];
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        let key = KeyPair::generate().map_err(|e| err(format!("key: {e}")))?;
        let cert = params
            .signed_by(&key, &issuer)
            .map_err(|e| err(format!("certificate for {}: {e}", names[0])))?;
        write_file(cert_path, cert.pem().as_bytes(), 0o600)?;
        write_file(key_path, key.serialize_pem().as_bytes(), 0o600)
    }
}

/// The CA's parameters; rebuilt identically whenever the CA signs (the issuer's
/// name and key identifier come from these and the CA key).
fn ca_params() -> CertificateParams {
    let mut p = CertificateParams::default();
    p.distinguished_name = DistinguishedName::new();
    p.distinguished_name
        .push(DnType::CommonName, "dual-photography rig CA");
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    p
}

/// Agent names are DNS labels: they go into certificates and file names.
pub fn check_agent_name(name: &str) -> Result<(), NetError> {
    let ok = !name.is_empty()
        && name.len() <= 63
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-')
        && !name.starts_with('-')
        && !name.ends_with('-');
    if ok {
        Ok(())
    } else {
        Err(err(format!(
            "agent name {name:?}: use 1-63 lowercase letters, digits and inner hyphens"
        )))
    }
}

fn write_file(path: &Path, bytes: &[u8], mode: u32) -> Result<(), NetError> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(path)
        .map_err(|e| err(format!("{}: {e}", path.display())))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| err(format!("{}: {e}", path.display())))
}

/// Reads a private key file, refusing one that others can read.
pub fn read_key_file(path: &Path) -> Result<String, NetError> {
    let meta = std::fs::metadata(path).map_err(|e| err(format!("{}: {e}", path.display())))?;
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(err(format!(
            "{}: private key is readable by others (mode {mode:03o}); run chmod 600 {}",
            path.display(),
            path.display()
        )));
    }
    std::fs::read_to_string(path).map_err(|e| err(format!("{}: {e}", path.display())))
}

fn load_certs(path: &Path) -> Result<Vec<CertificateDer<'static>>, NetError> {
    let certs: Vec<_> = CertificateDer::pem_file_iter(path)
        .map_err(|e| err(format!("{}: {e}", path.display())))?
        .collect::<Result<_, _>>()
        .map_err(|e| err(format!("{}: {e}", path.display())))?;
    if certs.is_empty() {
        return Err(err(format!(
            "{}: no certificate in the file",
            path.display()
        )));
    }
    Ok(certs)
}

fn load_key(path: &Path) -> Result<PrivateKeyDer<'static>, NetError> {
    let pem = read_key_file(path)?;
    PrivateKeyDer::from_pem_slice(pem.as_bytes())
        .map_err(|e| err(format!("{}: {e}", path.display())))
}

fn roots(ca: &Path) -> Result<Arc<rustls::RootCertStore>, NetError> {
    let mut roots = rustls::RootCertStore::empty();
    for c in load_certs(ca)? {
        roots
            .add(c)
            .map_err(|e| err(format!("{}: {e}", ca.display())))?;
    }
    Ok(Arc::new(roots))
}

/// ring, for its build time and size (dependencies.md); rustls deprecates its
/// default provider only for lacking post-quantum key exchange.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// Keep-alive and idle timeout of every rig connection.
#[derive(Clone, Copy, Debug)]
pub struct Liveness {
    pub keep_alive: Duration,
    pub idle_timeout: Duration,
}

impl Default for Liveness {
    fn default() -> Self {
        Liveness {
            keep_alive: Duration::from_millis(500),
            idle_timeout: Duration::from_secs(2),
        }
    }
}

fn transport(l: Liveness) -> Arc<quinn::TransportConfig> {
    let mut t = quinn::TransportConfig::default();
    t.keep_alive_interval(Some(l.keep_alive));
    t.max_idle_timeout(Some(
        quinn::IdleTimeout::try_from(l.idle_timeout).expect("idle timeout within QUIC's range"),
    ));
    t.max_concurrent_uni_streams(256u32.into());
    t.stream_receive_window((16u32 << 20).into());
    t.receive_window((64u32 << 20).into());
    t.send_window(64 << 20);
    // BBR paces by measured bandwidth and round trip instead of halving on
    // every loss: camera networks drop packets that are not congestion.
    t.congestion_controller_factory(Arc::new(quinn::congestion::BbrConfig::default()));
    // Ask the peer to acknowledge within 1 ms (QUIC's ACK frequency
    // extension; both ends are quinn). BBR keeps the window near the path's
    // tiny bandwidth-delay product on a LAN, so a burst of a level's results
    // waits for acknowledgements, and a flight's last odd packet was
    // acknowledged only after the default 25 ms delay: agents' results
    // reached the coordinator 36-68 ms after they were sent, at 16 agents.
    let mut ack = quinn::AckFrequencyConfig::default();
    ack.max_ack_delay(Some(Duration::from_millis(1)));
    t.ack_frequency_config(Some(ack));
    Arc::new(t)
}

/// The coordinator's endpoint config: its certificate, and client certificates
/// required and verified against the rig CA.
pub fn server_config(
    ca: &Path,
    cert: &Path,
    key: &Path,
    l: Liveness,
) -> Result<quinn::ServerConfig, NetError> {
    let verifier =
        rustls::server::WebPkiClientVerifier::builder_with_provider(roots(ca)?, provider())
            .build()
            .map_err(|e| err(format!("client verifier: {e}")))?;
    let mut tls = rustls::ServerConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| err(e.to_string()))?
        .with_client_cert_verifier(verifier)
        .with_single_cert(load_certs(cert)?, load_key(key)?)
        .map_err(|e| err(format!("{}: {e}", cert.display())))?;
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let quic = QuicServerConfig::try_from(tls).map_err(|e| err(e.to_string()))?;
    let mut cfg = quinn::ServerConfig::with_crypto(Arc::new(quic));
    cfg.transport_config(transport(l));
    Ok(cfg)
}

/// An agent's endpoint config: the rig CA as the only root, its own certificate.
pub fn client_config(
    ca: &Path,
    cert: &Path,
    key: &Path,
    l: Liveness,
) -> Result<quinn::ClientConfig, NetError> {
    let mut tls = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| err(e.to_string()))?
        .with_root_certificates(roots(ca)?)
        .with_client_auth_cert(load_certs(cert)?, load_key(key)?)
        .map_err(|e| err(format!("{}: {e}", cert.display())))?;
    tls.alpn_protocols = vec![ALPN.to_vec()];
    let quic = QuicClientConfig::try_from(tls).map_err(|e| err(e.to_string()))?;
    let mut cfg = quinn::ClientConfig::new(Arc::new(quic));
    cfg.transport_config(transport(l));
    Ok(cfg)
}

/// The receive and send buffer every QUIC socket of the rig asks the kernel
/// for. At the end of a level every agent sends its columns at once, and the
/// coordinator's one socket takes all of them: with Linux's default 208 KB,
/// 16 agents' bursts overflowed it (about 200 datagrams dropped a bench run,
/// `RcvbufErrors` in `/proc/net/snmp`), and each loss cost QUIC a
/// retransmission timeout, tens of milliseconds, on a level's results or a
/// frame's schedule.
pub const SOCKET_BUFFER_BYTES: usize = 4 << 20;

/// A QUIC endpoint on a UDP socket bound to `bind`, its buffers raised to
/// [`SOCKET_BUFFER_BYTES`] where the kernel allows (Linux caps a request at
/// `net.core.rmem_max` and `wmem_max`; below it, this says so once, and the
/// endpoint works with what it got). `server`: the coordinator's config;
/// `None` for an agent, which only connects.
pub fn endpoint(
    bind: std::net::SocketAddr,
    server: Option<quinn::ServerConfig>,
) -> std::io::Result<quinn::Endpoint> {
    let socket = std::net::UdpSocket::bind(bind)?;
    let (recv, send) = raise_buffers(&socket);
    // Linux reports twice what it grants (the other half is its bookkeeping).
    if recv.min(send) < SOCKET_BUFFER_BYTES {
        tracing::info!(
            recv_bytes = recv,
            send_bytes = send,
            wanted = SOCKET_BUFFER_BYTES,
            "the UDP socket's buffers are below what the rig asks (raise net.core.rmem_max and net.core.wmem_max): bursts of columns may be dropped and resent"
        );
    } else {
        tracing::debug!(recv_bytes = recv, send_bytes = send, "UDP socket buffers");
    }
    let runtime = quinn::default_runtime()
        .ok_or_else(|| std::io::Error::other("no async runtime for the QUIC endpoint"))?;
    quinn::Endpoint::new(quinn::EndpointConfig::default(), server, socket, runtime)
}

/// Asks for [`SOCKET_BUFFER_BYTES`] each way; returns the receive and send
/// buffer sizes the kernel then reports.
fn raise_buffers(socket: &std::net::UdpSocket) -> (usize, usize) {
    let s = socket2::SockRef::from(socket);
    let _ = s.set_recv_buffer_size(SOCKET_BUFFER_BYTES);
    let _ = s.set_send_buffer_size(SOCKET_BUFFER_BYTES);
    (
        s.recv_buffer_size().unwrap_or(0),
        s.send_buffer_size().unwrap_or(0),
    )
}

/// Checks that the peer's (already CA-verified) certificate names `name`.
pub fn peer_is(conn: &quinn::Connection, name: &str) -> Result<(), NetError> {
    let certs = conn
        .peer_identity()
        .and_then(|id| id.downcast::<Vec<CertificateDer<'static>>>().ok())
        .ok_or_else(|| err("the peer presented no certificate"))?;
    let leaf = certs
        .first()
        .ok_or_else(|| err("the peer presented no certificate"))?;
    let ee = webpki::EndEntityCert::try_from(leaf)
        .map_err(|e| err(format!("peer certificate: {e:?}")))?;
    let sn = ServerName::try_from(name.to_string())
        .map_err(|_| err(format!("{name:?} is not a valid name")))?;
    ee.verify_is_valid_for_subject_name(&sn)
        .map_err(|_| err(format!("the peer's certificate is not issued to {name:?}")))
}

/// Writes one framed message.
pub async fn write_message<T: Serialize>(
    send: &mut quinn::SendStream,
    msg: &T,
) -> Result<(), WireError> {
    send.write_all(&wire::encode(msg))
        .await
        .map_err(|e| WireError::Stream {
            what: "write",
            detail: e.to_string(),
        })
}

/// Writes one framed opaque blob.
pub async fn write_blob(send: &mut quinn::SendStream, blob: &[u8]) -> Result<(), WireError> {
    let len = (blob.len() as u32).to_le_bytes();
    for chunk in [&len[..], blob] {
        send.write_all(chunk).await.map_err(|e| WireError::Stream {
            what: "write",
            detail: e.to_string(),
        })?;
    }
    Ok(())
}

async fn read_exact(
    recv: &mut quinn::RecvStream,
    what: &'static str,
    buf: &mut [u8],
) -> Result<bool, WireError> {
    use quinn::ReadExactError;
    match recv.read_exact(buf).await {
        Ok(()) => Ok(true),
        Err(ReadExactError::FinishedEarly(0)) => Ok(false),
        Err(ReadExactError::FinishedEarly(got)) => Err(WireError::Truncated {
            what,
            got,
            expected: buf.len(),
        }),
        Err(ReadExactError::ReadError(e)) => Err(WireError::Stream {
            what,
            detail: e.to_string(),
        }),
    }
}

/// Reads one framed blob of at most `limit` bytes; `None` at a clean end of stream.
pub async fn read_blob(
    recv: &mut quinn::RecvStream,
    what: &'static str,
    limit: u32,
) -> Result<Option<Vec<u8>>, WireError> {
    let mut prefix = [0u8; 4];
    if !read_exact(recv, what, &mut prefix).await? {
        return Ok(None);
    }
    let len = wire::check_len(what, prefix, limit)?;
    let mut body = vec![0u8; len];
    if !read_exact(recv, what, &mut body).await? && len > 0 {
        return Err(WireError::Truncated {
            what,
            got: 0,
            expected: len,
        });
    }
    Ok(Some(body))
}

/// Reads one framed message; `None` at a clean end of stream.
pub async fn read_message<T: DeserializeOwned>(
    recv: &mut quinn::RecvStream,
    what: &'static str,
    limit: u32,
) -> Result<Option<T>, WireError> {
    match read_blob(recv, what, limit).await? {
        None => Ok(None),
        Some(body) => wire::decode(what, &body).map(Some),
    }
}

/// Nanoseconds since the Unix epoch on this host's clock.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kernel's cap on a socket buffer request (`net.core.<name>`).
    fn sysctl(name: &str) -> usize {
        std::fs::read_to_string(format!("/proc/sys/net/core/{name}"))
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    }

    #[test]
    fn sockets_get_the_buffers_the_kernel_allows() {
        let plain = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let default = socket2::SockRef::from(&plain).recv_buffer_size().unwrap();
        let raised = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let (recv, send) = raise_buffers(&raised);
        // Linux grants min(request, cap) and reports twice that.
        assert_eq!(recv, 2 * SOCKET_BUFFER_BYTES.min(sysctl("rmem_max")));
        assert_eq!(send, 2 * SOCKET_BUFFER_BYTES.min(sysctl("wmem_max")));
        assert!(recv >= default, "{recv} < the default {default}");
    }

    #[test]
    fn pki_files_and_key_permissions() {
        let dir = std::env::temp_dir().join(format!("pki-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let pki = RigPki::new(&dir);
        pki.init(&[]).unwrap();
        assert!(pki
            .init(&[])
            .unwrap_err()
            .0
            .contains("already holds a rig CA"));
        let (cert, key) = pki.issue_agent("agent-0").unwrap();
        for f in [&cert, &key, &pki.ca_key(), &pki.coordinator_key()] {
            let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", f.display());
        }
        assert!(pki.issue_agent("Agent_0").is_err());
        assert!(pki.issue_agent("agent-0").is_err());
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = read_key_file(&key).unwrap_err().0;
        assert!(e.contains("readable by others (mode 644)"), "{e}");
        assert!(client_config(&pki.ca_cert(), &cert, &key, Liveness::default()).is_err());
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
        client_config(&pki.ca_cert(), &cert, &key, Liveness::default()).unwrap();
        server_config(
            &pki.ca_cert(),
            &pki.coordinator_cert(),
            &pki.coordinator_key(),
            Liveness::default(),
        )
        .unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
