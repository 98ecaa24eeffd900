//! TLS and mutual TLS against the real server (in-process, port 0), with certificates the
//! test makes (rcgen): a CA, the server's certificate, and client certificates that are good,
//! from another CA, and expired. HTTP is spoken over a tokio-rustls client, gRPC through
//! tonic over the same. Refused: no client certificate, a wrong one, an expired one, plain
//! text; served: a good one. The server's files are replaced while it runs: new connections
//! get the new certificate, an open connection keeps working, a broken file is not taken.

mod common;

use std::{
    net::SocketAddr,
    path::{Path, PathBuf},
    sync::Arc,
    time::Duration,
};

use common::{TestConfig, pb_pose, pb_request, pose_json, start};
use rcgen::{
    BasicConstraints, CertificateParams, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, SanType,
    date_time_ymd,
};
use rustls::{
    ClientConfig, RootCertStore,
    pki_types::{CertificateDer, PrivateKeyDer, ServerName, pem::PemObject},
};
use sdr_gain::{grpc::pb::pose_completion_client::PoseCompletionClient, tls::TlsFiles};
use serde_json::json;
use tokio::{
    io::{AsyncReadExt, AsyncWriteExt},
    net::TcpStream,
};
use tokio_rustls::{TlsConnector, client::TlsStream};

/// A CA that signs certificates.
struct Ca {
    /// Its certificate (DER).
    cert: CertificateDer<'static>,
    /// The same, PEM.
    pem: String,
    /// Its key and name, to sign with.
    issuer: Issuer<'static, KeyPair>,
}

impl Ca {
    fn new(name: &str) -> Ca {
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, name);
        let cert = params.self_signed(&key).unwrap();
        Ca {
            cert: cert.der().clone(),
            pem: cert.pem(),
            issuer: Issuer::new(params, key),
        }
    }

    /// A leaf for `usage`, valid over `[from, to]` (years), as (chain PEM, key PEM, DER).
    fn leaf(
        &self,
        usage: ExtendedKeyUsagePurpose,
        years: (i32, i32),
    ) -> (String, String, CertificateDer<'static>) {
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        params
            .subject_alt_names
            .push(SanType::IpAddress([127, 0, 0, 1].into()));
        params.extended_key_usages = vec![usage];
        params.not_before = date_time_ymd(years.0, 1, 1);
        params.not_after = date_time_ymd(years.1, 1, 1);
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        (cert.pem(), key.serialize_pem(), cert.der().clone())
    }
}

const NOW: (i32, i32) = (2020, 2100);

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    // write then rename, so the server never reads half a file
    let tmp = dir.join(format!("{name}.tmp"));
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, &p).unwrap();
    p
}

/// A client configuration trusting `ca`, presenting `client` (chain PEM, key PEM) if any.
fn client_config(
    ca: &Ca,
    client: Option<&(String, String, CertificateDer<'static>)>,
    alpn: &[u8],
) -> Arc<ClientConfig> {
    let mut roots = RootCertStore::empty();
    roots.add(ca.cert.clone()).unwrap();
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots);
    let mut config = match client {
        None => builder.with_no_client_auth(),
        Some((chain, key, _)) => {
            let chain = vec![CertificateDer::from_pem_slice(chain.as_bytes()).unwrap()];
            let key = PrivateKeyDer::from_pem_slice(key.as_bytes()).unwrap();
            builder.with_client_auth_cert(chain, key).unwrap()
        }
    };
    config.alpn_protocols = vec![alpn.to_vec()];
    Arc::new(config)
}

/// A TLS connection to `addr`, or the error of the handshake.
async fn connect(
    addr: SocketAddr,
    config: Arc<ClientConfig>,
) -> std::io::Result<TlsStream<TcpStream>> {
    let tcp = TcpStream::connect(addr).await?;
    TlsConnector::from(config)
        .connect(ServerName::try_from("localhost").unwrap(), tcp)
        .await
}

/// One `POST /v1/complete` on `tls`: the status line, or `None` if the connection failed
/// (with TLS 1.3 a refused client certificate shows on the first read, not the handshake).
async fn post(tls: &mut TlsStream<TcpStream>) -> Option<String> {
    let body = serde_json::to_vec(&json!({ "poses": [pose_json(&[4])] })).unwrap();
    let mut req = format!(
        "POST /v1/complete HTTP/1.1\r\nhost: localhost\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    req.extend_from_slice(&body);
    tls.write_all(&req).await.ok()?;
    let mut buf = vec![0u8; 16 * 1024];
    let n = tokio::time::timeout(Duration::from_secs(5), tls.read(&mut buf))
        .await
        .ok()?
        .ok()?;
    (n > 0).then(|| {
        String::from_utf8_lossy(&buf[..n])
            .lines()
            .next()
            .unwrap_or("")
            .to_string()
    })
}

/// Connects and posts: the status line, or `None` when refused.
async fn attempt(addr: SocketAddr, config: Arc<ClientConfig>) -> Option<String> {
    let mut tls = connect(addr, config).await.ok()?;
    post(&mut tls).await
}

async fn grpc_call(addr: SocketAddr, config: Arc<ClientConfig>) -> Result<(), String> {
    let channel = common::channel_over(move || connect(addr, config.clone()))
        .await
        .map_err(|e| format!("connect: {e}"))?;
    PoseCompletionClient::new(channel)
        .complete(pb_request(vec![pb_pose(&[4])]))
        .await
        .map(|_| ())
        .map_err(|e| format!("{:?}: {}", e.code(), e.message()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_serves_good_clients_only_and_reloads_its_files() {
    let dir = std::env::temp_dir().join(format!("sdr-gain-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ca = Ca::new("sdr-gain test CA");
    let other = Ca::new("another CA");
    let (server_pem, server_key, server_der) = ca.leaf(ExtendedKeyUsagePurpose::ServerAuth, NOW);
    let files = TlsFiles {
        cert: write(&dir, "server.pem", &server_pem),
        key: write(&dir, "server.key", &server_key),
        client_ca: Some(write(&dir, "ca.pem", &ca.pem)),
        reload_interval: Duration::from_millis(100),
    };
    let server = start(TestConfig {
        tls: Some(files.clone()),
        ..TestConfig::default()
    })
    .await;

    let good = ca.leaf(ExtendedKeyUsagePurpose::ClientAuth, NOW);
    let wrong = other.leaf(ExtendedKeyUsagePurpose::ClientAuth, NOW);
    let expired = ca.leaf(ExtendedKeyUsagePurpose::ClientAuth, (2020, 2021));
    let h1 = b"http/1.1";
    for (what, client, served) in [
        ("a good client certificate", Some(&good), true),
        ("no client certificate", None, false),
        ("another CA's certificate", Some(&wrong), false),
        ("an expired certificate", Some(&expired), false),
    ] {
        let status = attempt(server.http, client_config(&ca, client, h1)).await;
        assert_eq!(
            status.as_deref().is_some_and(|s| s.contains(" 200 ")),
            served,
            "HTTP, {what}: {status:?}"
        );
        let grpc = grpc_call(server.grpc, client_config(&ca, client, b"h2")).await;
        assert_eq!(grpc.is_ok(), served, "gRPC, {what}: {grpc:?}");
    }
    // plain text to the TLS port: no answer
    let mut tcp = TcpStream::connect(server.http).await.unwrap();
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n")
        .await
        .unwrap();
    let mut buf = [0u8; 1024];
    let n = tokio::time::timeout(Duration::from_secs(5), tcp.read(&mut buf))
        .await
        .unwrap()
        .unwrap_or(0);
    assert!(
        !String::from_utf8_lossy(&buf[..n]).contains("200"),
        "plain HTTP is not served"
    );

    // the server's certificate replaced: new connections get it, an open one keeps working
    let mut open = connect(server.http, client_config(&ca, Some(&good), h1))
        .await
        .unwrap();
    assert!(post(&mut open).await.unwrap().contains(" 200 "));
    assert_eq!(peer_cert(&open), server_der);
    let (new_pem, new_key, new_der) = ca.leaf(ExtendedKeyUsagePurpose::ServerAuth, NOW);
    write(&dir, "server.key", &new_key);
    write(&dir, "server.pem", &new_pem);
    let renewed = eventually(|| async {
        let t = connect(server.http, client_config(&ca, Some(&good), h1))
            .await
            .ok()?;
        (peer_cert(&t) == new_der).then_some(())
    })
    .await;
    assert!(renewed.is_some(), "new connections get the new certificate");
    assert!(
        post(&mut open).await.unwrap().contains(" 200 "),
        "the open connection keeps working"
    );
    assert!(
        grpc_call(server.grpc, client_config(&ca, Some(&good), b"h2"))
            .await
            .is_ok()
    );

    // a broken file is not taken: the last good certificate stays
    write(&dir, "server.pem", "not a certificate");
    tokio::time::sleep(Duration::from_millis(400)).await;
    let t = connect(server.http, client_config(&ca, Some(&good), h1))
        .await
        .unwrap();
    assert_eq!(peer_cert(&t), new_der);
    server.stop().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}

fn peer_cert(t: &TlsStream<TcpStream>) -> CertificateDer<'static> {
    t.get_ref()
        .1
        .peer_certificates()
        .expect("a server certificate")[0]
        .clone()
        .into_owned()
}

/// Polls `f` every 50 ms for up to 5 s until it gives `Some`.
async fn eventually<F, Fut>(f: F) -> Option<()>
where
    F: Fn() -> Fut,
    Fut: Future<Output = Option<()>>,
{
    for _ in 0..100 {
        if f().await.is_some() {
            return Some(());
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    None
}
