//! gRPC client side: channels to the server, and a codec that sends the pre-encoded bodies as
//! they are and decodes no more of an answer than the run needs.
//!
//! The messages are the service's own (`sdr_gain::grpc::pb`, generated from
//! `proto/sdrgain/v1/sdrgain.proto`); the method paths come from its service name. The
//! generated `PoseCompletionClient` would encode each request with prost during the call,
//! which would put the encoding in the measured path, hence [`tonic::client::Grpc`] with the
//! codec below.

use std::{
    error::Error as StdError,
    fmt,
    future::Future,
    io,
    marker::PhantomData,
    net::SocketAddr,
    pin::Pin,
    sync::{
        Arc,
        atomic::{AtomicU64, Ordering},
    },
    task::{Context, Poll},
    time::Duration,
};

use bytes::{Buf, BufMut, Bytes};
use hyper_util::rt::TokioIo;
use prost::Message;
use sdr_gain::grpc::{SERVICE_NAME, pb};
use tokio::net::TcpStream;
use tonic::{
    Status,
    codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder},
    codegen::{Service, http::uri::PathAndQuery},
    transport::{Channel, Endpoint, Uri},
};

use crate::{failure::Failure, unary::Unary};

/// Stream window the client grants the server per call (bytes): a 256-pose answer is
/// ~150 kB, more than HTTP/2's default 64 kB, and the generator must not be what throttles.
const STREAM_WINDOW: u32 = 4 << 20;
/// Connection window the client grants the server (bytes).
const CONNECTION_WINDOW: u32 = 16 << 20;

/// The path of a `PoseCompletion` method.
pub fn method(name: &str) -> Result<PathAndQuery, String> {
    PathAndQuery::try_from(format!("/{SERVICE_NAME}/{name}"))
        .map_err(|e| format!("bad method path for {name}: {e}"))
}

/// A TCP connection to the server could not be opened (so that errors can tell a dead server
/// from a broken connection).
#[derive(Debug)]
pub struct ConnectFailed(pub io::Error);

impl fmt::Display for ConnectFailed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "cannot connect: {}", self.0)
    }
}

impl StdError for ConnectFailed {
    fn source(&self) -> Option<&(dyn StdError + 'static)> {
        Some(&self.0)
    }
}

/// Opens TCP connections (TCP_NODELAY) to one address and counts them.
#[derive(Clone)]
pub struct Connector {
    /// The server's gRPC address.
    addr: SocketAddr,
    /// Connections opened so far (shared by every channel of the run).
    opened: Arc<AtomicU64>,
}

impl Service<Uri> for Connector {
    type Response = TokioIo<TcpStream>;
    type Error = ConnectFailed;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, ConnectFailed>> + Send>>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), ConnectFailed>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, _uri: Uri) -> Self::Future {
        let (addr, opened) = (self.addr, self.opened.clone());
        Box::pin(async move {
            let stream = TcpStream::connect(addr).await.map_err(ConnectFailed)?;
            stream.set_nodelay(true).map_err(ConnectFailed)?;
            opened.fetch_add(1, Ordering::Relaxed);
            Ok(TokioIo::new(stream))
        })
    }
}

/// `count` channels, each its own HTTP/2 connection to `addr` (opened on first use and
/// reopened after a failure), counting connections in `opened`.
pub fn channels(
    addr: SocketAddr,
    authority: &str,
    count: usize,
    connect_timeout: Duration,
    opened: Arc<AtomicU64>,
) -> Result<Vec<Channel>, String> {
    let endpoint = Endpoint::from_shared(format!("http://{authority}"))
        .map_err(|e| format!("--grpc-addr {authority:?}: {e}"))?
        .connect_timeout(connect_timeout)
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW);
    Ok((0..count)
        .map(|_| {
            endpoint.connect_with_connector_lazy(Connector {
                addr,
                opened: opened.clone(),
            })
        })
        .collect())
}

/// Something the codec can write: a pre-encoded message, or a stream frame.
pub trait Payload: Send + Sync + 'static {
    /// Writes the encoded message.
    fn write(self, dst: &mut EncodeBuf<'_>);
}

impl Payload for Bytes {
    fn write(self, dst: &mut EncodeBuf<'_>) {
        dst.put_slice(&self);
    }
}

/// One `CompleteStreamRequest`: its number and its pre-encoded `request` field.
pub struct Frame {
    /// `frame_id`, echoed by the server (answers are matched against it).
    pub id: u64,
    /// `request` (field 2), already encoded.
    pub body: Bytes,
}

impl Payload for Frame {
    fn write(self, dst: &mut EncodeBuf<'_>) {
        prost::encoding::uint64::encode(1, &self.id, dst);
        dst.put_slice(&self.body);
    }
}

/// What the codec reads from an answer.
pub trait Answer: Sized + Send + Sync + 'static {
    /// Reads one message (the buffer holds exactly one).
    fn read(src: &mut DecodeBuf<'_>) -> Result<Self, Status>;
}

/// A unary answer: a status OK is the success; the poses themselves are not decoded (as the
/// HTTP side does not parse its JSON answers either).
impl Answer for () {
    fn read(src: &mut DecodeBuf<'_>) -> Result<(), Status> {
        src.advance(src.remaining());
        Ok(())
    }
}

/// The head of a `CompleteStreamResponse`: its frame number and its error, if any. The
/// `response` field (2) is skipped over without being decoded.
#[derive(Clone, PartialEq, Message)]
pub struct AnswerHead {
    /// `frame_id` of the frame answered.
    #[prost(uint64, tag = "1")]
    pub frame_id: u64,
    /// Why the frame failed, if it did.
    #[prost(message, optional, tag = "3")]
    pub error: Option<pb::Error>,
}

impl Answer for AnswerHead {
    fn read(src: &mut DecodeBuf<'_>) -> Result<AnswerHead, Status> {
        AnswerHead::decode(src).map_err(|e| Status::internal(format!("bad answer: {e}")))
    }
}

/// Writes [`Payload`]s, reads [`Answer`]s.
pub struct Raw<E, D>(PhantomData<fn(E) -> D>);

impl<E, D> Default for Raw<E, D> {
    fn default() -> Self {
        Raw(PhantomData)
    }
}

impl<E: Payload, D: Answer> Codec for Raw<E, D> {
    type Encode = E;
    type Decode = D;
    type Encoder = Raw<E, D>;
    type Decoder = Raw<E, D>;

    fn encoder(&mut self) -> Self::Encoder {
        Raw::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        Raw::default()
    }
}

impl<E: Payload, D: Answer> Encoder for Raw<E, D> {
    type Item = E;
    type Error = Status;

    fn encode(&mut self, item: E, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        item.write(dst);
        Ok(())
    }
}

impl<E: Payload, D: Answer> Decoder for Raw<E, D> {
    type Item = D;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<D>, Status> {
        D::read(src).map(Some)
    }
}

/// A gRPC client of the service over [`Channel`]s.
pub fn client(channel: Channel) -> tonic::client::Grpc<Channel> {
    tonic::client::Grpc::new(channel).max_decoding_message_size(usize::MAX)
}

/// Unary `Complete` calls spread over channels.
pub struct UnaryTarget {
    /// The channels (each its own connection).
    channels: Vec<Channel>,
    /// The pre-encoded requests.
    bodies: Arc<[Bytes]>,
    /// `/sdrgain.v1.PoseCompletion/Complete`.
    path: PathAndQuery,
}

impl UnaryTarget {
    /// Calls on `channels` with `bodies`.
    pub fn new(channels: Vec<Channel>, bodies: Arc<[Bytes]>) -> Result<UnaryTarget, String> {
        if channels.is_empty() || bodies.is_empty() {
            return Err("no channels or no bodies".into());
        }
        Ok(UnaryTarget {
            channels,
            bodies,
            path: method("Complete")?,
        })
    }
}

impl Unary for UnaryTarget {
    fn bodies(&self) -> usize {
        self.bodies.len()
    }

    async fn call(&self, slot: usize, body: usize) -> Result<(), Failure> {
        let channel = self.channels[slot % self.channels.len()].clone();
        let mut grpc = client(channel);
        grpc.ready().await.map_err(|e| {
            crate::failure::source_failure(Some(&e)).unwrap_or_else(|| Failure::transport(&e))
        })?;
        let request = tonic::Request::new(self.bodies[body % self.bodies.len()].clone());
        grpc.unary::<Bytes, (), _>(request, self.path.clone(), Raw::<Bytes, ()>::default())
            .await
            .map(|_| ())
            .map_err(|s| crate::failure::classify_grpc(&s))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_paths_name_the_service() {
        assert_eq!(
            method("Complete").unwrap().as_str(),
            "/sdrgain.v1.PoseCompletion/Complete"
        );
    }

    #[test]
    fn frames_encode_as_stream_requests() {
        let inner = pb::CompleteRequest {
            layout: 2,
            min_confidence: 0.5,
            poses: vec![],
        };
        let body = pb::CompleteStreamRequest {
            frame_id: 0,
            request: Some(inner.clone()),
        }
        .encode_to_vec();
        let mut buf = bytes::BytesMut::new();
        prost::encoding::uint64::encode(1, &123_456_789u64, &mut buf);
        buf.put_slice(&body);
        let frame = pb::CompleteStreamRequest::decode(buf.freeze()).unwrap();
        assert_eq!(frame.frame_id, 123_456_789);
        assert_eq!(frame.request, Some(inner));
    }

    #[test]
    fn answer_heads_skip_the_response() {
        let answer = pb::CompleteStreamResponse {
            frame_id: 42,
            result: Some(pb::complete_stream_response::Result::Response(
                pb::CompleteResponse {
                    model: "m@1".into(),
                    layout: 1,
                    poses: vec![pb::CompletedPose::default(); 3],
                    ..Default::default()
                },
            )),
        };
        let head = AnswerHead::decode(answer.encode_to_vec().as_slice()).unwrap();
        assert_eq!((head.frame_id, head.error), (42, None));
        let failed = pb::CompleteStreamResponse {
            frame_id: 7,
            result: Some(pb::complete_stream_response::Result::Error(pb::Error {
                code: 3,
                reason: "invalid_argument".into(),
                message: "poses: too many".into(),
            })),
        };
        let head = AnswerHead::decode(failed.encode_to_vec().as_slice()).unwrap();
        assert_eq!(head.frame_id, 7);
        assert_eq!(head.error.map(|e| e.code), Some(3));
    }
}
