//! The file format that checkpoints and model files share: f32 tensors in a safetensors file
//! (PyTorch's layout, readable by any safetensors reader) whose `__metadata__` holds one JSON
//! document under its owner's key and a CRC-32 over that JSON and every tensor's name, length
//! and bytes. safetensors checks its own framing but not the values, so the CRC is what makes
//! any flipped byte a refused file instead of a wrong model.

use std::collections::HashMap;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::world::NamedTensor;

const CRC_KEY: &str = "gpmpc.crc32";

/// The CRC over `meta_json` and the tensors taken in name order (a safetensors file does not
/// keep the order they were written in).
fn crc_of(meta_json: &str, tensors: &[(&str, &[u8])]) -> u32 {
    let mut sorted: Vec<_> = tensors.to_vec();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut h = crc32fast::Hasher::new();
    h.update(meta_json.as_bytes());
    for (name, data) in sorted {
        h.update(name.as_bytes());
        h.update(&(data.len() as u64).to_le_bytes());
        h.update(data);
    }
    h.finalize()
}

/// The file holding `tensors`, with `meta_json` under `meta_key` and the CRC over both.
pub fn encode(meta_key: &str, meta_json: String, tensors: &[NamedTensor]) -> Result<Vec<u8>, String> {
    let bytes: Vec<(&str, &[usize], Vec<u8>)> =
        tensors.iter().map(|t| (t.name.as_str(), t.shape.as_slice(), t.data.iter().flat_map(|v| v.to_le_bytes()).collect())).collect();
    let crc = crc_of(&meta_json, &bytes.iter().map(|(n, _, d)| (*n, d.as_slice())).collect::<Vec<_>>());
    let views = bytes
        .iter()
        .map(|(n, s, d)| TensorView::new(Dtype::F32, s.to_vec(), d).map(|v| (n.to_string(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    let metadata: HashMap<String, String> = [(meta_key.to_string(), meta_json), (CRC_KEY.to_string(), format!("{crc:08x}"))].into();
    safetensors::serialize(views, Some(metadata)).map_err(|e| e.to_string())
}

/// Reads a file that [`encode`] wrote under `meta_key` and checks its CRC: the JSON and the
/// tensors in name order. The error says what is wrong with the file.
pub fn decode(bytes: &[u8], meta_key: &str) -> Result<(String, Vec<NamedTensor>), String> {
    let not_safetensors = |e: safetensors::SafeTensorError| format!("not a safetensors file (truncated or another format): {e}");
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(not_safetensors)?;
    let st = SafeTensors::deserialize(bytes).map_err(not_safetensors)?;
    let md = header.metadata().as_ref().ok_or("the file has no metadata")?;
    let meta_json = md.get(meta_key).ok_or_else(|| format!("the file's metadata has no {meta_key}"))?;
    let crc_hex = md.get(CRC_KEY).ok_or_else(|| format!("the file's metadata has no {CRC_KEY}"))?;
    let want = u32::from_str_radix(crc_hex, 16).map_err(|_| format!("{CRC_KEY} is not hex: {crc_hex:?}"))?;
    let views = st.tensors();
    let got = crc_of(meta_json, &views.iter().map(|(n, v)| (n.as_str(), v.data())).collect::<Vec<_>>());
    if got != want {
        return Err(format!("the file is corrupt: checksum mismatch (stored {want:08x}, computed {got:08x})"));
    }
    let mut tensors = Vec::with_capacity(views.len());
    for (name, v) in views {
        if v.dtype() != Dtype::F32 {
            return Err(format!("tensor {name}: dtype {:?}, expected F32", v.dtype()));
        }
        let data = v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
        tensors.push(NamedTensor { name, shape: v.shape().to_vec(), data });
    }
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    Ok((meta_json.clone(), tensors))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tensors() -> Vec<NamedTensor> {
        vec![
            NamedTensor { name: "b".into(), shape: vec![2, 3], data: vec![1.0, -2.0, 3.5, f32::MIN_POSITIVE, 0.0, 6.0] },
            NamedTensor { name: "a".into(), shape: vec![1], data: vec![9.0] },
        ]
    }

    #[test]
    fn round_trip_is_bit_exact_in_name_order_and_readable_as_plain_safetensors() {
        let bytes = encode("k", "{\"x\":1}".into(), &tensors()).unwrap();
        let (meta, back) = decode(&bytes, "k").unwrap();
        let mut want = tensors();
        want.sort_by(|a, b| a.name.cmp(&b.name));
        assert_eq!((meta.as_str(), back), ("{\"x\":1}", want));
        assert_eq!(SafeTensors::deserialize(&bytes).unwrap().tensor("b").unwrap().shape(), &[2, 3]);
    }

    #[test]
    fn damage_and_another_owners_key_are_refused_by_name() {
        let bytes = encode("k", "{\"x\":1}".into(), &tensors()).unwrap();
        assert!(decode(&bytes, "other").unwrap_err().contains("no other"));
        for cut in [0, 7, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode(&bytes[..cut], "k").unwrap_err().contains("not a safetensors file"), "cut at {cut}");
        }
        // A flip inside the tensors' bytes leaves a valid safetensors file: only the CRC sees it.
        let mut flipped = bytes.clone();
        let n = flipped.len();
        flipped[n - 3] ^= 1;
        assert!(decode(&flipped, "k").unwrap_err().contains("corrupt: checksum mismatch"));
        for i in (0..bytes.len()).step_by(5) {
            let mut bad = bytes.clone();
            bad[i] ^= 0x10;
            assert!(decode(&bad, "k").is_err(), "byte {i} flipped and still read");
        }
    }
}
