//! The gRPC service end to end on 127.0.0.1:0.

use std::sync::Arc;
use std::time::Duration;

use proto::replay as pb;
use replay::grpc::client::{BlockingClient, ClientConfig, ClientTls};
use replay::grpc::server::{serve, ReplayService, ServiceConfig, TlsIdentity};
use replay::limiter::RateLimiterConfig;
use replay::table::{InsertStep, Table, TableConfig};
use replay::PackedObservation;
use replay::ReplayError;
use testkit::grpc::{assert_too_large, channel, list_services, InProcess};

fn obs(tag: f32) -> PackedObservation {
    PackedObservation::pack(&testkit::observation(0.05, tag))
}

fn episode(id: u64, len: u32) -> Vec<InsertStep> {
    let mut steps = InsertStep::episode(id, len, 0.0, 2, |t| obs(t as f32));
    for s in &mut steps {
        s.action = 3 * s.step;
        s.reward = -0.01 * s.step as f32;
    }
    steps
}

fn start(table: TableConfig, svc: ServiceConfig) -> InProcess {
    let tls = svc.tls.is_some();
    let service = ReplayService::new(Arc::new(Table::new(table).unwrap()), svc);
    InProcess::start(tls, |listener, shutdown| serve(service, listener, shutdown))
}

/// [`start`] on [`small_table`] with the default service config as `f`
/// changes it.
fn start_with(f: impl FnOnce(&mut ServiceConfig)) -> InProcess {
    let mut svc = ServiceConfig::default();
    f(&mut svc);
    start(small_table(), svc)
}

fn small_table() -> TableConfig {
    TableConfig {
        capacity: 1000,
        limiter: RateLimiterConfig {
            samples_per_insert: 4.0,
            min_size_to_sample: 4,
            error_buffer: 64.0,
        },
        sample_batch: 16,
        ..TableConfig::default()
    }
}

#[test]
fn insert_sample_update_info_and_checkpoint_over_grpc() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(
        small_table(),
        ServiceConfig {
            checkpoint_dir: Some(dir.path().to_path_buf()),
            ..ServiceConfig::default()
        },
    );
    let mut c = BlockingClient::connect(&server.addr, ClientConfig::default()).unwrap();
    let mut steps = episode(1, 4);
    steps.extend(episode(2, 3));
    let out = c.insert(&steps).unwrap();
    assert_eq!(out, (0..7).map(Ok).collect::<Vec<_>>());
    let batch = c.sample(16, Duration::from_secs(5)).unwrap();
    assert_eq!(batch.len(), 16);
    for s in &batch {
        assert_eq!(*s.observation, obs(s.observation.objects[8]));
        assert_eq!(s.policy_version, 2);
        assert!(s.weight > 0.0 && s.weight <= 1.0);
        if let Some(n) = &s.next_observation {
            assert_eq!(n.objects[8], s.observation.objects[8] + 1.0);
        }
    }
    let out = c
        .update_priorities(&batch.iter().map(|s| (s.key, 0.5)).collect::<Vec<_>>())
        .unwrap();
    assert_eq!((out.updated, out.evicted, out.unknown), (16, 0, 0));
    let info = c.info().unwrap();
    assert_eq!((info.size, info.inserts), (7, 7));
    // The open sample stream draws a few batches ahead of the caller.
    assert!(
        info.samples.is_multiple_of(16) && (16..=160).contains(&info.samples),
        "{}",
        info.samples
    );
    let path = c.checkpoint().unwrap();
    assert!(std::path::Path::new(&path).join("DONE").is_file(), "{path}");
}

#[test]
fn malformed_messages_are_rejected_and_the_stream_goes_on() {
    let server = start(small_table(), ServiceConfig::default());
    let mut c = BlockingClient::connect(&server.addr, ClientConfig::default()).unwrap();
    let mut steps = episode(5, 2);
    let mut bad = steps[0].clone();
    bad.episode = 6;
    bad.reward = f32::INFINITY;
    steps.insert(1, bad);
    let mut shape = episode(7, 1).remove(0);
    shape.observation.as_mut().unwrap().ee_history.truncate(3);
    steps.push(shape);
    let out = c.insert(&steps).unwrap();
    assert!(out[0].is_ok() && out[2].is_ok());
    assert!(
        out[1].as_ref().unwrap_err().contains("not finite"),
        "{:?}",
        out[1]
    );
    assert!(
        out[3].as_ref().unwrap_err().contains("ee_history"),
        "{:?}",
        out[3]
    );
    assert_eq!(c.info().unwrap().rejected, 2);
    // Keys never issued are skipped and counted; bad priorities and bad
    // batch sizes are INVALID_ARGUMENT.
    let out = c.update_priorities(&[(999, 1.0)]).unwrap();
    assert_eq!((out.updated, out.unknown), (0, 1));
    match c.update_priorities(&[(0, -1.0)]) {
        Err(ReplayError::Rpc {
            code: tonic::Code::InvalidArgument,
            message,
        }) => assert!(message.contains("finite and >= 0"), "{message}"),
        other => panic!("{other:?}"),
    }
    match c.sample(0, Duration::from_millis(10)) {
        Err(ReplayError::Rpc {
            code: tonic::Code::InvalidArgument,
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
    // A starving sampler gets DEADLINE_EXCEEDED with the reason.
    match c.sample(16, Duration::from_millis(100)) {
        Err(ReplayError::Rpc {
            code: tonic::Code::DeadlineExceeded,
            message,
        }) => {
            assert!(message.contains("not enough data"), "{message}")
        }
        other => panic!("{other:?}"),
    }
    // Health service and reflection answer.
    server.rt.block_on(async {
        let ch = channel(&server.addr).await;
        let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "safepicking.replay.v1.Replay".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
        let _ = pb::InfoRequest {};
        // Reflection lists the replay service, not the other services of
        // the shared descriptor set (policy, parameters).
        assert_eq!(list_services(ch).await, ["safepicking.replay.v1.Replay"]);
    });
}

#[test]
fn a_client_without_a_server_fails_after_its_retries() {
    let cfg = ClientConfig {
        max_retries: 2,
        backoff: Duration::from_millis(10),
        ..ClientConfig::default()
    };
    let t = std::time::Instant::now();
    match BlockingClient::connect("http://127.0.0.1:1", cfg) {
        Err(ReplayError::Rpc {
            code: tonic::Code::Unavailable,
            message,
        }) => assert!(message.contains("3 attempts"), "{message}"),
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("connected to nothing"),
    }
    assert!(t.elapsed() >= Duration::from_millis(30));
}

#[test]
fn tls_serves_clients_that_trust_the_certificate_and_no_one_else() {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let cert_pem = ck.cert.pem().into_bytes();
    let server = start(
        small_table(),
        ServiceConfig {
            tls: Some(TlsIdentity {
                cert_pem: cert_pem.clone(),
                key_pem: ck.signing_key.serialize_pem().into_bytes(),
            }),
            ..ServiceConfig::default()
        },
    );
    assert!(server.addr.starts_with("https://"));
    let trusted = ClientConfig {
        tls: Some(ClientTls {
            ca_pem: cert_pem,
            domain: Some("localhost".into()),
        }),
        max_retries: 0,
        ..ClientConfig::default()
    };
    let mut c = BlockingClient::connect(&server.addr, trusted.clone()).unwrap();
    let out = c.insert(&episode(1, 3)).unwrap();
    assert!(out.iter().all(|r| r.is_ok()), "{out:?}");
    assert_eq!(c.info().unwrap().size, 3);

    // A client that trusts another authority is refused the handshake.
    let other = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let stranger = ClientConfig {
        tls: Some(ClientTls {
            ca_pem: other.cert.pem().into_bytes(),
            domain: Some("localhost".into()),
        }),
        ..trusted.clone()
    };
    let refused = BlockingClient::connect(&server.addr, stranger).and_then(|mut c| c.info());
    assert!(refused.is_err(), "{refused:?}");
    // Plaintext to a TLS port fails too, and https without a CA is a config error.
    let plain = server.addr.replace("https://", "http://");
    let no_tls = ClientConfig {
        max_retries: 0,
        ..ClientConfig::default()
    };
    assert!(BlockingClient::connect(&plain, no_tls.clone())
        .and_then(|mut c| c.info())
        .is_err());
    assert!(matches!(
        BlockingClient::connect(&server.addr, no_tls),
        Err(ReplayError::Config(_))
    ));
}

#[test]
fn an_oversized_message_is_refused_with_a_clear_status_and_counted() {
    let server = start_with(|s| s.max_message_bytes = 50_000);
    let mut c = BlockingClient::connect(&server.addr, ClientConfig::default()).unwrap();
    match c.insert(&episode(1, 2)) {
        Err(ReplayError::Rpc { code, message }) => {
            assert_too_large(code, &message);
            testkit::assert_contains(&message, &["too large"]);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(c.info().unwrap().rejected, 1);
    assert_eq!(c.info().unwrap().size, 0);
}

/// Batches of 4 for as long as the stream lasts, each waiting up to ten minutes.
fn waiting_request() -> pb::SampleRequest {
    pb::SampleRequest {
        batch_size: 4,
        batches: 0,
        timeout_ms: 600_000,
    }
}

/// `n` Sample streams of [`waiting_request`], open.
async fn waiting_samplers(
    ch: &tonic::transport::Channel,
    n: usize,
) -> Vec<tonic::Streaming<pb::SampleBatch>> {
    let mut streams = Vec::with_capacity(n);
    for _ in 0..n {
        let mut c = pb::replay_client::ReplayClient::new(ch.clone());
        streams.push(c.sample(waiting_request()).await.unwrap().into_inner());
    }
    streams
}

#[test]
fn samplers_that_go_away_free_their_waits_and_draw_nothing() {
    let server = start(small_table(), ServiceConfig::default());
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let ch = channel(&server.addr).await;
        // 40 samplers wait on the empty table with a ten-minute timeout...
        let streams = waiting_samplers(&ch, 40).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        // ...and go away.
        drop(streams);
        tokio::time::sleep(Duration::from_millis(500)).await;
    });
    // Data arrives: nothing is drawn for the samplers that left.
    let mut c = BlockingClient::connect(&server.addr, ClientConfig::default()).unwrap();
    c.insert(&episode(1, 8)).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(
        c.info().unwrap().samples,
        0,
        "samples drawn for gone samplers"
    );
    // A live sampler is served at once.
    let t = std::time::Instant::now();
    assert_eq!(c.sample(4, Duration::from_secs(5)).unwrap().len(), 4);
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
}

#[test]
fn a_batch_wider_than_the_rate_limiter_band_is_refused_at_once() {
    // error_buffer 64: the band is 128 samples wide.
    let server = start(small_table(), ServiceConfig::default());
    let mut c = BlockingClient::connect(&server.addr, ClientConfig::default()).unwrap();
    c.insert(&episode(1, 8)).unwrap();
    let t = std::time::Instant::now();
    let err = c.sample(129, Duration::from_secs(30)).unwrap_err();
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    let msg = err.to_string();
    testkit::assert_contains(&msg, &["can never be drawn", "128"]);
    // Filled to the band's top (20 inserts x 4 = 80 = centre 16 + 64), the
    // widest batch is drawn.
    c.insert(&episode(2, 12)).unwrap();
    assert_eq!(c.sample(128, Duration::from_secs(5)).unwrap().len(), 128);
}

#[test]
fn samplers_beyond_the_waiting_bound_are_refused_at_once_and_admitted_once_others_leave() {
    let server = start_with(|s| s.max_waiting_samplers = 4);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let ch = channel(&server.addr).await;
        let waiting = waiting_samplers(&ch, 4).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        // A fifth would wait too: refused at once, not after ten minutes.
        let mut c = pb::replay_client::ReplayClient::new(ch.clone());
        let mut fifth = c.sample(waiting_request()).await.unwrap().into_inner();
        let err = tokio::time::timeout(Duration::from_secs(5), fifth.message())
            .await
            .expect("answered at once")
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::ResourceExhausted, "{err}");
        assert!(err.message().contains("4 samplers"), "{err}");
        // Once the four leave, a new sampler may wait again (and times out
        // with the limiter's reason, as any sampler on an empty table).
        drop(waiting);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut again = c
            .sample(pb::SampleRequest {
                timeout_ms: 500,
                ..waiting_request()
            })
            .await
            .unwrap()
            .into_inner();
        let err = again.message().await.unwrap_err();
        assert_eq!(err.code(), tonic::Code::DeadlineExceeded, "{err}");
    });
}
