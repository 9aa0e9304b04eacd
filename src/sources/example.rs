//! `tf.train.Example` as prost messages (`tensorflow/core/example/{example,feature}.proto`).
//!
//! Written by hand rather than generated: the schema is five messages that have not changed in
//! years, and hand-written structs need no build script. Byte lists decode as [`Bytes`] slices
//! of the record buffer, so image bytes are never copied while decoding. prost accepts packed
//! and unpacked repeated numeric fields alike, and map entries in any order, as proto3 requires.

use std::collections::HashMap;

use bytes::Bytes;
use prost::Message;

/// A serialized `tf.train.Example`: one RLDS episode in a TFDS shard.
#[derive(Clone, PartialEq, Message)]
pub struct Example {
    /// Field 1: the feature map.
    #[prost(message, optional, tag = "1")]
    pub features: Option<Features>,
}

/// `tf.train.Features`: flat feature keys to values.
#[derive(Clone, PartialEq, Message)]
pub struct Features {
    /// Field 1: `map<string, Feature>`.
    #[prost(map = "string, message", tag = "1")]
    pub feature: HashMap<String, Feature>,
}

/// `tf.train.Feature`: one of three list kinds.
#[derive(Clone, PartialEq, Message)]
pub struct Feature {
    /// The list this feature holds (`None` for an empty `Feature`).
    #[prost(oneof = "FeatureKind", tags = "1, 2, 3")]
    pub kind: Option<FeatureKind>,
}

/// The value lists a `tf.train.Feature` can hold.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum FeatureKind {
    /// Field 1: byte strings (images, text, encoded tensors).
    #[prost(message, tag = "1")]
    BytesList(BytesList),
    /// Field 2: float32 values.
    #[prost(message, tag = "2")]
    FloatList(FloatList),
    /// Field 3: int64 values (also every bool and integer dtype).
    #[prost(message, tag = "3")]
    Int64List(Int64List),
}

/// `tf.train.BytesList`.
#[derive(Clone, PartialEq, Message)]
pub struct BytesList {
    /// Field 1: the byte strings.
    #[prost(bytes = "bytes", repeated, tag = "1")]
    pub value: Vec<Bytes>,
}

/// `tf.train.FloatList`.
#[derive(Clone, PartialEq, Message)]
pub struct FloatList {
    /// Field 1: the floats (packed on the wire by TensorFlow's writer).
    #[prost(float, repeated, tag = "1")]
    pub value: Vec<f32>,
}

/// `tf.train.Int64List`.
#[derive(Clone, PartialEq, Message)]
pub struct Int64List {
    /// Field 1: the integers (packed varints on the wire by TensorFlow's writer).
    #[prost(int64, repeated, tag = "1")]
    pub value: Vec<i64>,
}

impl FeatureKind {
    /// The wire name of this list kind, as TensorFlow calls it.
    pub fn name(&self) -> &'static str {
        match self {
            FeatureKind::BytesList(_) => "bytes_list",
            FeatureKind::FloatList(_) => "float_list",
            FeatureKind::Int64List(_) => "int64_list",
        }
    }

    /// Number of values in the list.
    pub fn len(&self) -> usize {
        match self {
            FeatureKind::BytesList(l) => l.value.len(),
            FeatureKind::FloatList(l) => l.value.len(),
            FeatureKind::Int64List(l) => l.value.len(),
        }
    }

    /// True when the list holds no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Decodes one record's payload.
pub fn decode_example(data: Bytes) -> Result<Example, prost::DecodeError> {
    Example::decode(data)
}

/// Builds Examples for writers (fixtures, the synthetic benchmark set, the demo simulator).
#[derive(Default)]
pub struct ExampleBuilder {
    features: HashMap<String, Feature>,
}

impl ExampleBuilder {
    /// An empty Example.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets `key` to a float list.
    pub fn floats(&mut self, key: &str, value: Vec<f32>) -> &mut Self {
        self.set(key, FeatureKind::FloatList(FloatList { value }))
    }

    /// Sets `key` to an int64 list.
    pub fn ints(&mut self, key: &str, value: Vec<i64>) -> &mut Self {
        self.set(key, FeatureKind::Int64List(Int64List { value }))
    }

    /// Sets `key` to a bytes list.
    pub fn bytes(&mut self, key: &str, value: Vec<Bytes>) -> &mut Self {
        self.set(key, FeatureKind::BytesList(BytesList { value }))
    }

    fn set(&mut self, key: &str, kind: FeatureKind) -> &mut Self {
        self.features
            .insert(key.to_string(), Feature { kind: Some(kind) });
        self
    }

    /// Serializes the Example. Map entries are written in sorted key order so the same
    /// content always gives the same bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut keys: Vec<&String> = self.features.keys().collect();
        keys.sort();
        let mut features_buf = Vec::new();
        for key in keys {
            let feature = &self.features[key];
            // A map entry is a message {1: key, 2: value}.
            let entry_len = prost::encoding::string::encoded_len(1, key)
                + prost::encoding::message::encoded_len(2, feature);
            prost::encoding::encode_key(
                1,
                prost::encoding::WireType::LengthDelimited,
                &mut features_buf,
            );
            prost::encoding::encode_varint(entry_len as u64, &mut features_buf);
            prost::encoding::string::encode(1, key, &mut features_buf);
            prost::encoding::message::encode(2, feature, &mut features_buf);
        }
        let mut out = Vec::with_capacity(features_buf.len() + 8);
        prost::encoding::encode_key(1, prost::encoding::WireType::LengthDelimited, &mut out);
        prost::encoding::encode_varint(features_buf.len() as u64, &mut out);
        out.extend_from_slice(&features_buf);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builder_round_trips_and_is_deterministic() {
        let mut b = ExampleBuilder::new();
        b.floats("steps/action", vec![1.5, -2.0])
            .ints("steps/is_first", vec![1, 0, -3])
            .bytes(
                "steps/language_instruction",
                vec![Bytes::from_static(b"pick")],
            );
        let bytes = b.encode();
        assert_eq!(bytes, b.encode());
        let ex = decode_example(Bytes::from(bytes)).unwrap();
        let f = ex.features.unwrap().feature;
        assert_eq!(f.len(), 3);
        match f["steps/is_first"].kind.as_ref().unwrap() {
            FeatureKind::Int64List(l) => assert_eq!(l.value, vec![1, 0, -3]),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn unpacked_floats_are_accepted() {
        // FloatList with two unpacked entries: tag (1 << 3 | 5) then 4 LE bytes each.
        let mut list = vec![];
        for v in [1.0f32, 2.5] {
            list.push(0x0d);
            list.extend_from_slice(&v.to_le_bytes());
        }
        let fl = FloatList::decode(&list[..]).unwrap();
        assert_eq!(fl.value, vec![1.0, 2.5]);
    }
}
