//! The `mqmt.v1` wire protocol, generated from `proto/mqmt/v1/mqmt.proto`
//! at build time without a system `protoc` ([`v1`]), and what every server
//! and client of it shares: the bearer token ([`auth`]), binding,
//! announcing and dialling addresses with or without TLS ([`transport`]),
//! Prometheus series ([`metrics`]), and the flags that set all of these
//! up in every process ([`flags`]).

pub mod auth;
pub mod flags;
pub mod metrics;
pub mod transport;

/// Messages and the coordinator, learner and replay services.
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("mqmt.v1");
}

/// The encoded file descriptor set of `mqmt.v1`, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/mqmt_descriptor.bin"));
