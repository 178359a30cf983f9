//! TLS end to end across processes: a master serving on TLS with a self-signed certificate, a real
//! worker that trusts it rendering a run to its deadline; a client without the CA, and a plain-text
//! client, get nothing.

use std::time::Duration;

use gridlight_frames::WorkerReport;
use gridlight_tests::{check_counts, free_port, serve_command, worker_command};

#[test]
fn a_run_over_tls_completes_and_untrusting_clients_get_nothing() {
    let d = tempfile::tempdir().unwrap();
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, key) = (d.path().join("cert.pem"), d.path().join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    let token = d.path().join("token");
    std::fs::write(&token, "tls-test-token-0123456789").unwrap();
    let port = free_port();
    let out = d.path().join("out");
    let listen = format!("--listen=127.0.0.1:{port}");
    let mut master = serve_command(
        &token,
        &out,
        &[
            "--frames=0..4",
            "--width=32",
            "--height=24",
            "--deadline=8s",
            &listen,
        ],
    )
    .stderr(std::process::Stdio::null())
    .arg("--tls-cert")
    .arg(&cert)
    .arg("--tls-key")
    .arg(&key)
    .spawn()
    .unwrap();
    let url = format!("https://localhost:{port}");
    let worker = |ca: Option<&std::path::Path>, url: &str, log: &str| {
        let mut c = worker_command(url, &token, &d.path().join("cache"));
        c.args(["--max-wait", "3"])
            .arg("--report")
            .arg(d.path().join(log).with_extension("json"))
            .stderr(std::fs::File::create(d.path().join(log)).unwrap());
        if let Some(ca) = ca {
            c.arg("--tls-ca").arg(ca);
        }
        c.spawn().unwrap()
    };
    let mut good = worker(Some(&cert), &url, "good.log");
    // Without the CA the certificate is not trusted; over plain HTTP the server speaks TLS only.
    let mut untrusting = worker(None, &url, "untrusting.log");
    let mut plain = worker(None, &format!("http://127.0.0.1:{port}"), "plain.log");
    let st = master.wait().unwrap();
    assert!(st.success());
    assert!(good.wait().unwrap().success());
    for (w, log) in [
        (&mut untrusting, "untrusting.log"),
        (&mut plain, "plain.log"),
    ] {
        let t = std::time::Instant::now();
        while w.try_wait().unwrap().is_none() && t.elapsed() < Duration::from_secs(30) {
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = w.kill();
        let text = std::fs::read_to_string(d.path().join(log)).unwrap();
        let report = WorkerReport::read(&d.path().join(log).with_extension("json")).unwrap();
        assert!(
            report.registrations.is_empty() && !report.finished,
            "{log}: a worker without TLS trust registered: {report:?}; {text}"
        );
    }
    let s = check_counts(&out);
    assert!(
        s["samples_accepted"].as_u64().unwrap() > 0,
        "nothing rendered over TLS"
    );
    let good = WorkerReport::read(&d.path().join("good.json")).unwrap();
    assert!(
        good.registrations.len() == 1 && good.finished && good.results_accepted > 0,
        "{good:?}"
    );
}
