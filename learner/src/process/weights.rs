//! The learner's `WatchWeights` service: every actor streams each
//! version of the weights as it is published, newest first after a
//! reconnect.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use mqmt_proto::auth::Check;
use mqmt_proto::transport;
use mqmt_proto::v1::learner_server::{Learner as LearnerRpc, LearnerServer};
use mqmt_proto::v1::{WatchWeightsRequest, WeightsChunk};
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

/// One version of the weights, ready to stream.
pub(crate) struct Published {
    pub(crate) version: u64,
    pub(crate) updates: u64,
    pub(crate) at_us: i64,
    pub(crate) bytes: Vec<u8>,
}

pub(crate) type Weights = tokio::sync::watch::Receiver<Option<Arc<Published>>>;
pub(crate) type WeightsTx = tokio::sync::watch::Sender<Option<Arc<Published>>>;

pub(crate) struct LearnerService {
    weights: Weights,
    /// Set when training is over: the streams then end cleanly (the
    /// actors stop). A learner that stops early (cancelled, asked to
    /// stop, failed) ends them with UNAVAILABLE, so that actors wait for
    /// the learner that goes on from its checkpoint.
    ended: Arc<AtomicBool>,
}

/// The bytes per chunk of a weights message (well under gRPC's 4 MB
/// default, so no client needs its limit raised).
pub(crate) const CHUNK: usize = 1 << 20;

#[tonic::async_trait]
impl LearnerRpc for LearnerService {
    type WatchWeightsStream =
        Pin<Box<dyn Stream<Item = Result<WeightsChunk, Status>> + Send + 'static>>;

    async fn watch_weights(
        &self,
        request: Request<WatchWeightsRequest>,
    ) -> Result<Response<Self::WatchWeightsStream>, Status> {
        let after = request.into_inner().after_version;
        let mut rx = self.weights.clone();
        let ended = self.ended.clone();
        let (tx, out) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            let mut sent = after;
            // A stream that asks for what follows a version this learner
            // never had (its predecessor's: the learner was restarted)
            // gets the current weights first.
            let mut first = true;
            loop {
                let current = rx.borrow_and_update().clone();
                let fresh = |w: &Arc<Published>| w.version > sent || (first && w.version != after);
                if let Some(w) = current.filter(fresh) {
                    first = false;
                    sent = w.version;
                    let total = w.bytes.len() as u64;
                    for (i, data) in w.bytes.chunks(CHUNK).enumerate() {
                        let chunk = WeightsChunk {
                            version: w.version,
                            total_size: total,
                            offset: (i * CHUNK) as u64,
                            data: data.to_vec(),
                            updates: w.updates,
                            published_unix_us: w.at_us,
                        };
                        if tx.send(Ok(chunk)).await.is_err() {
                            return;
                        }
                    }
                    let queued_us = (mqmt_proto::transport::now_us() - w.at_us).max(0);
                    super::counters().broadcast.observe(queued_us as f64 / 1e6);
                }
                // The sender dropping ends the stream.
                if rx.changed().await.is_err() {
                    if !ended.load(Ordering::SeqCst) {
                        let _ = tx
                            .send(Err(Status::unavailable("the learner stopped")))
                            .await;
                    }
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(out),
        )))
    }
}

/// Serves `WatchWeights` (with health and reflection) on `listener` until
/// `shutdown`.
pub(crate) async fn serve(
    listener: tokio::net::TcpListener,
    token: Option<String>,
    (weights, ended): (Weights, Arc<AtomicBool>),
    shutdown: CancellationToken,
) -> Result<(), super::Error> {
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_serving::<LearnerServer<LearnerService>>()
        .await;
    tonic::transport::Server::builder()
        .layer(tonic::service::InterceptorLayer::new(Check::new(token)))
        .add_service(health)
        .add_service(transport::reflection()?)
        .add_service(LearnerServer::new(LearnerService { weights, ended }))
        .serve_with_incoming_shutdown(transport::incoming(listener), shutdown.cancelled_owned())
        .await
        .map_err(super::Error::from)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mqmt_proto::v1::learner_client::LearnerClient;
    use tokio_stream::StreamExt;

    /// A learner's weights server on loopback with one version published,
    /// and an actor's stream of it after its first chunk.
    async fn streaming() -> (
        WeightsTx,
        Arc<AtomicBool>,
        tonic::Streaming<WeightsChunk>,
        CancellationToken,
    ) {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = tokio::sync::watch::channel(None);
        let ended = Arc::new(AtomicBool::new(false));
        let stop = CancellationToken::new();
        tokio::spawn(serve(listener, None, (rx, ended.clone()), stop.clone()));
        tx.send_replace(Some(Arc::new(Published {
            version: 1,
            updates: 25,
            at_us: 0,
            bytes: vec![7; 10],
        })));
        let channel = transport::channel(&addr.to_string()).unwrap();
        let mut client = LearnerClient::new(channel);
        let mut stream = loop {
            match client
                .watch_weights(WatchWeightsRequest { after_version: 0 })
                .await
            {
                Ok(s) => break s.into_inner(),
                Err(_) => tokio::time::sleep(std::time::Duration::from_millis(20)).await,
            }
        };
        let first = stream.next().await.unwrap().unwrap();
        assert_eq!((first.version, first.data.len()), (1, 10));
        (tx, ended, stream, stop)
    }

    #[tokio::test]
    async fn the_weight_streams_end_cleanly_when_training_is_over() {
        let (tx, ended, mut stream, stop) = streaming().await;
        ended.store(true, Ordering::SeqCst);
        drop(tx);
        assert!(stream.next().await.is_none());
        stop.cancel();
    }

    #[tokio::test]
    async fn a_learner_that_stops_early_leaves_its_actors_waiting_for_the_next() {
        let (tx, _ended, mut stream, stop) = streaming().await;
        drop(tx);
        let e = stream.next().await.unwrap().unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unavailable);
        stop.cancel();
    }
}
