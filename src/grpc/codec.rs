//! The gRPC protobuf codec: prost messages decoded from one contiguous slice and encoded into
//! a reused `Vec`, then handed to tonic in one piece.
//!
//! tonic's own prost codec reads and writes through its frame buffers one varint at a time,
//! and every such call goes through `Buf`/`BufMut` bookkeeping: with a pose request of
//! hundreds of nested keypoint messages that was about a quarter of the server's CPU under
//! load. A plain slice and a plain `Vec` make the same calls a few inlined instructions each.
//! Wire format as tonic's (the gRPC tests and the fuzz target run through it). A message that
//! cannot be decoded is INVALID_ARGUMENT naming where it broke (prost's field path): it is
//! the caller's fault, and `proto/` keeps INTERNAL for the model failing.

use std::marker::PhantomData;

use bytes::{Buf, BufMut};
use prost::Message;
use tonic::{
    Status,
    codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder},
};

/// The codec the generated service and client use (`build.rs` names it).
#[derive(Debug, Clone, Copy)]
pub struct SliceCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for SliceCodec<T, U> {
    fn default() -> Self {
        SliceCodec(PhantomData)
    }
}

impl<T, U> Codec for SliceCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = SliceEncoder<T>;
    type Decoder = SliceDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        SliceEncoder {
            scratch: Vec::new(),
            _message: PhantomData,
        }
    }

    fn decoder(&mut self) -> Self::Decoder {
        SliceDecoder(PhantomData)
    }
}

/// Encodes into `scratch`, then copies it into tonic's frame in one go.
#[derive(Debug)]
pub struct SliceEncoder<T> {
    /// Reused across the messages of one call (a stream's answers).
    scratch: Vec<u8>,
    /// The message type.
    _message: PhantomData<T>,
}

impl<T: Message> Encoder for SliceEncoder<T> {
    type Item = T;
    type Error = Status;

    fn encode(&mut self, item: T, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        encode_into(&item, &mut self.scratch);
        dst.reserve(self.scratch.len());
        dst.put_slice(&self.scratch);
        Ok(())
    }
}

/// Encodes `item` into `scratch` (cleared first), as the encoder does for every answer.
pub fn encode_into(item: &impl Message, scratch: &mut Vec<u8>) {
    scratch.clear();
    scratch.reserve(item.encoded_len());
    // `encode` would walk the whole message once more for its length, only to check a
    // capacity that a Vec does not need (it grows); `encode_raw` writes the same bytes.
    item.encode_raw(scratch);
}

/// Decodes from the message's bytes as one slice (copied together only if tonic's buffer
/// holds them in pieces).
#[derive(Debug)]
pub struct SliceDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for SliceDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        let n = src.remaining();
        let decoded = if src.chunk().len() >= n {
            let item = U::decode(&src.chunk()[..n]);
            src.advance(n);
            item
        } else {
            U::decode(src.copy_to_bytes(n).as_ref())
        };
        decoded.map(Some).map_err(|e| {
            Status::invalid_argument(format!("the request is not a valid protobuf message: {e}"))
        })
    }
}
