//! Parameters over iceoryx2 shared memory, for subscribers on the
//! learner's host: a publish-subscribe service with a history of one, so a
//! late joiner gets the latest version at once; a subscriber that falls
//! behind keeps only the newest (safe overflow). Message: version (u64
//! little endian), then the blob. iceoryx2 handles are not `Send`: each
//! side lives on the thread that made it.

use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::Published;

/// A shared-memory failure, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("parameters over shared memory: {0}")]
pub struct ShmParamsError(String);

fn err(what: &str, e: impl std::fmt::Debug) -> ShmParamsError {
    ShmParamsError(format!("{what}: {e:?}"))
}

type Factory = PubSubFactory<ipc::Service, [u8], ()>;

fn open(service: &str) -> Result<(Node<ipc::Service>, Factory), ShmParamsError> {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| err("creating a node", e))?;
    let name: ServiceName = service
        .try_into()
        .map_err(|e| err(&format!("service name {service:?}"), e))?;
    let factory = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .max_publishers(1)
        .max_subscribers(64)
        .open_or_create()
        .map_err(|e| err(&format!("opening {service:?}"), e))?;
    Ok((node, factory))
}

/// The learner's side.
pub struct ShmParamPublisher {
    _node: Node<ipc::Service>,
    _factory: PubSubFactory<ipc::Service, [u8], ()>,
    publisher: Publisher<ipc::Service, [u8], ()>,
}

impl ShmParamPublisher {
    /// Creates the service `service`; `max_blob` sizes the first slots (larger
    /// blobs still fit).
    pub fn new(service: &str, max_blob: usize) -> Result<Self, ShmParamsError> {
        let (node, factory) = open(service)?;
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(max_blob + 8)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| err("creating the publisher", e))?;
        Ok(Self {
            _node: node,
            _factory: factory,
            publisher,
        })
    }

    /// Hands the latest version to subscribers that joined since the last
    /// call or publication (cheap when none did; call it regularly).
    pub fn serve_late_joiners(&self) {
        if let Err(e) = self.publisher.update_connections() {
            tracing::debug!(error = ?e, "parameter subscribers: connection update failed");
        }
    }

    /// Makes `blob` the current version for every subscriber.
    pub fn publish(&self, version: u64, blob: &[u8]) -> Result<(), ShmParamsError> {
        let mut msg = Vec::with_capacity(8 + blob.len());
        msg.extend_from_slice(&version.to_le_bytes());
        msg.extend_from_slice(blob);
        let sample = self
            .publisher
            .loan_slice_uninit(msg.len())
            .map_err(|e| err("loaning shared memory", e))?;
        sample
            .write_from_slice(&msg)
            .send()
            .map_err(|e| err("sending", e))?;
        Ok(())
    }
}

/// A subscriber's side.
pub struct ShmParamSubscriber {
    _node: Node<ipc::Service>,
    _factory: PubSubFactory<ipc::Service, [u8], ()>,
    subscriber: Subscriber<ipc::Service, [u8], ()>,
}

impl ShmParamSubscriber {
    /// Opens (or creates) the service; the latest version, if one was
    /// published, arrives with the first [`ShmParamSubscriber::latest`].
    pub fn new(service: &str) -> Result<Self, ShmParamsError> {
        let (node, factory) = open(service)?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(1)
            .history_request(1)
            .create()
            .map_err(|e| err("creating the subscriber", e))?;
        Ok(Self {
            _node: node,
            _factory: factory,
            subscriber,
        })
    }

    /// The newest version received since the last call, if any (non-blocking).
    pub fn latest(&self) -> Result<Option<Published>, ShmParamsError> {
        let mut newest = None;
        while let Some(s) = self.subscriber.receive().map_err(|e| err("receiving", e))? {
            let p = s.payload();
            if p.len() >= 8 {
                newest = Some(Published {
                    version: u64::from_le_bytes(p[..8].try_into().expect("8 bytes")),
                    blob: bytes::Bytes::copy_from_slice(&p[8..]),
                });
            }
        }
        Ok(newest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_subscriber_gets_the_latest_version_then_new_ones() {
        let name = format!("safepicking/test-params-{}", std::process::id());
        let p = ShmParamPublisher::new(&name, 16).unwrap();
        p.publish(1, &[1, 2, 3]).unwrap();
        p.publish(2, &[4, 5]).unwrap();
        let s = ShmParamSubscriber::new(&name).unwrap();
        // The history is delivered on the publisher's next send or connection update.
        let mut got = None;
        for _ in 0..200 {
            if let Some(v) = s.latest().unwrap() {
                got = Some(v);
                break;
            }
            p.serve_late_joiners();
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let got = got.expect("the latest version");
        assert_eq!((got.version, &got.blob[..]), (2, &[4u8, 5][..]));
        p.publish(3, &vec![9u8; 1000]).unwrap();
        let mut next = None;
        for _ in 0..200 {
            if let Some(v) = s.latest().unwrap() {
                next = Some(v);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let next = next.unwrap();
        assert_eq!((next.version, next.blob.len()), (3, 1000));
    }
}
