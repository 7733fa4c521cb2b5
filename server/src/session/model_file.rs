//! A model file: what ExportModel writes and ImportModel reads, to take a trained model from
//! one server (a simulator's) to another (a robot's). One safetensors file holding the served
//! snapshot's networks (inference weights, PyTorch's row-major `out × in` layout, named
//! `<net>.<layer>.weight` / `.bias`, LayerNorm as `.ln.weight` / `.ln.bias`) and its GP
//! correction (the planner's f32 copy, [`Correction::to_tensors`]); in the file's metadata
//! the session spec, the model's version and updates, the planning step it had reached, and
//! a CRC-32 over the metadata and every tensor ([`crate::store::signed_file`]). A reader
//! refuses any other format version.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::SessionSpec;
use crate::store::signed_file;
use crate::world::correction::Correction;
use crate::world::infer::{DenseLayer, InferenceMlp, Post};
use crate::world::{NamedTensor, Snapshot};

pub const FORMAT: u32 = 1;
const META_KEY: &str = "gpmpc.model";
const NETS: [&str; 5] = ["dynamics", "reward", "q1", "q2", "policy"];

#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    format: u32,
    spec: SessionSpec,
    model_version: u64,
    updates: u64,
    /// Transitions the exporting session had stored: where its exploration schedule stood.
    steps: u64,
    /// Per network, each layer's activation.
    posts: BTreeMap<String, Vec<String>>,
}

/// A model file read back: the spec it was exported with, the snapshot, and the planning
/// step the exporter had reached.
pub struct ModelFile {
    pub spec: SessionSpec,
    pub snapshot: Snapshot,
    pub steps: u64,
}

/// Why a model file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    /// Truncated, corrupt, or not a model file at all.
    #[error("{0}")]
    Invalid(String),
    /// A model file of a format this server does not read.
    #[error("model file format {0}; this server reads format {FORMAT}")]
    Format(u32),
}

fn post_name(p: &Post) -> &'static str {
    match p {
        Post::Identity => "identity",
        Post::Elu => "elu",
        Post::Tanh => "tanh",
        Post::LayerNormTanh { .. } => "layernorm_tanh",
    }
}

fn net<'a>(s: &'a Snapshot, name: &str) -> &'a InferenceMlp {
    match name {
        "dynamics" => &s.dynamics,
        "reward" => &s.reward,
        "q1" => &s.q1,
        "q2" => &s.q2,
        _ => &s.policy,
    }
}

/// The file for `snapshot`, served by a session of `spec` that has stored `steps`
/// transitions. Fails for a correction no file can carry (the spectral mixture).
pub fn encode(spec: &SessionSpec, snapshot: &Snapshot, steps: u64) -> Result<Vec<u8>, String> {
    let mut tensors = Vec::new();
    let mut posts = BTreeMap::new();
    for name in NETS {
        let mlp = net(snapshot, name);
        posts.insert(name.to_string(), mlp.layers.iter().map(|l| post_name(&l.post).to_string()).collect());
        for (l, layer) in mlp.layers.iter().enumerate() {
            // weight_t is `in × out` column-major: its buffer is the row-major `out × in`.
            let w = (0..layer.out_dim()).flat_map(|j| layer.weight_t.col_as_slice(j).iter().copied()).collect();
            tensors.push(NamedTensor { name: format!("{name}.{l}.weight"), shape: vec![layer.out_dim(), layer.in_dim()], data: w });
            tensors.push(NamedTensor { name: format!("{name}.{l}.bias"), shape: vec![layer.out_dim()], data: layer.bias.clone() });
            if let Post::LayerNormTanh { gamma, beta } = &layer.post {
                tensors.push(NamedTensor { name: format!("{name}.{l}.ln.weight"), shape: vec![gamma.len()], data: gamma.clone() });
                tensors.push(NamedTensor { name: format!("{name}.{l}.ln.bias"), shape: vec![beta.len()], data: beta.clone() });
            }
        }
    }
    if let Some(c) = &snapshot.correction {
        tensors.extend(c.to_tensors().ok_or("the spectral-mixture correction cannot be exported (its kernel has no planner copy to carry)")?);
    }
    let meta = Meta { format: FORMAT, spec: spec.clone(), model_version: snapshot.version, updates: snapshot.updates, steps, posts };
    let meta_json = serde_json::to_string(&meta).map_err(|e| e.to_string())?;
    signed_file::encode(META_KEY, meta_json, &tensors)
}

/// Reads and checks a model file: the checksum, the format, the spec, and that every network
/// has the shapes the spec's dimensions make.
pub fn decode(bytes: &[u8]) -> Result<ModelFile, ModelFileError> {
    let bad = |m: String| ModelFileError::Invalid(m);
    let (meta_json, tensors) = signed_file::decode(bytes, META_KEY).map_err(|e| bad(format!("not a model file: {e}")))?;
    let format = serde_json::from_str::<serde_json::Value>(&meta_json).ok().and_then(|v| v.get("format")?.as_u64()).unwrap_or(0);
    if format != FORMAT as u64 {
        return Err(ModelFileError::Format(format as u32));
    }
    let meta: Meta = serde_json::from_str(&meta_json).map_err(|e| bad(format!("{META_KEY}: {e}")))?;
    let spec = meta.spec;
    spec.config.validate().map_err(|e| bad(format!("the file's config.{e}")))?;
    if spec.obs_dim == 0 || spec.act_dim == 0 || spec.action_low.len() != spec.act_dim || spec.action_high.len() != spec.act_dim {
        return Err(bad(format!(
            "the file's spec has observation_dim {}, action_dim {} and {} / {} bounds",
            spec.obs_dim,
            spec.act_dim,
            spec.action_low.len(),
            spec.action_high.len()
        )));
    }
    let by_name: HashMap<String, NamedTensor> = tensors.into_iter().map(|t| (t.name.clone(), t)).collect();
    let (ds, da) = (spec.obs_dim, spec.act_dim);
    let mut nets = HashMap::new();
    for (name, (inp, out)) in NETS.iter().zip([(ds + da, ds), (ds + da, 1), (ds + da, 1), (ds + da, 1), (ds, da)]) {
        nets.insert(*name, read_net(name, meta.posts.get(*name), &by_name, inp, spec.config.model.hidden_dim as usize, out).map_err(bad)?);
    }
    let correction = match spec.config.gp.kernel_kind() {
        Some(kind) if by_name.contains_key("gp.0.weights") => {
            Some(Arc::new(Correction::from_tensors(kind, ds + da, ds + 1, &spec.config.gp, &by_name).map_err(|e| bad(format!("the GP correction: {e}")))?))
        }
        _ => None,
    };
    let mut take = |n: &str| nets.remove(n).expect("every net was read");
    let snapshot = Snapshot {
        version: meta.model_version,
        updates: meta.updates,
        obs_dim: ds,
        act_dim: da,
        dynamics: take("dynamics"),
        reward: take("reward"),
        q1: take("q1"),
        q2: take("q2"),
        policy: take("policy"),
        correction,
    };
    if !snapshot.is_finite() {
        return Err(bad("the model has non-finite weights".into()));
    }
    Ok(ModelFile { spec, snapshot, steps: meta.steps })
}

/// One network from its tensors: layers chained from `inp` inputs to `out` outputs.
/// Network `name` as the spec shapes it: `inp` inputs, layers of the spec's `hidden` width, `out`
/// outputs (what the session was admitted for; a file with wider or deeper networks is refused).
fn read_net(
    name: &str,
    posts: Option<&Vec<String>>,
    by_name: &HashMap<String, NamedTensor>,
    inp: usize,
    hidden: usize,
    out: usize,
) -> Result<InferenceMlp, String> {
    let posts = posts.filter(|p| !p.is_empty()).ok_or_else(|| format!("network {name} is missing"))?;
    if posts.len() != 3 {
        return Err(format!("network {name} has {} layers; the world model's networks have 3", posts.len()));
    }
    let tensor = |n: String| by_name.get(&n).ok_or_else(|| format!("tensor {n} is missing"));
    let mut layers = Vec::with_capacity(posts.len());
    let mut width = inp;
    for (l, post) in posts.iter().enumerate() {
        let w = tensor(format!("{name}.{l}.weight"))?;
        let b = tensor(format!("{name}.{l}.bias"))?;
        let (o, i) = match w.shape[..] {
            [o, i] => (o, i),
            _ => return Err(format!("tensor {name}.{l}.weight has shape {:?}", w.shape)),
        };
        if i != width || b.shape != [o] {
            return Err(format!("{name}.{l}: weight {:?} and bias {:?} do not follow a layer of {width} outputs", w.shape, b.shape));
        }
        if l + 1 < posts.len() && o != hidden {
            return Err(format!("{name}.{l} has {o} outputs; the spec's model.hidden_dim is {hidden}"));
        }
        let post = match post.as_str() {
            "identity" => Post::Identity,
            "elu" => Post::Elu,
            "tanh" => Post::Tanh,
            "layernorm_tanh" => {
                let (g, be) = (tensor(format!("{name}.{l}.ln.weight"))?, tensor(format!("{name}.{l}.ln.bias"))?);
                if g.shape != [o] || be.shape != [o] {
                    return Err(format!("{name}.{l}.ln: shapes {:?} / {:?}, expected [{o}]", g.shape, be.shape));
                }
                Post::LayerNormTanh { gamma: g.data.clone(), beta: be.data.clone() }
            }
            other => return Err(format!("{name}.{l}: unknown activation {other:?}")),
        };
        layers.push(DenseLayer::from_row_major(&w.data, o, i, b.data.clone(), post));
        width = o;
    }
    if width != out {
        return Err(format!("network {name} ends in {width} outputs; the spec's dimensions make {out}"));
    }
    Ok(InferenceMlp { layers })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AgentConfig;
    use rand::SeedableRng;

    fn spec() -> SessionSpec {
        let mut config = AgentConfig::default();
        config.model.hidden_dim = 16;
        SessionSpec { name: "m".into(), obs_dim: 3, act_dim: 1, action_low: vec![-2.0], action_high: vec![2.0], seed: 5, config }
    }

    fn snapshot(spec: &SessionSpec) -> Snapshot {
        let model = crate::world::WorldModel::new(spec.obs_dim, spec.act_dim, &spec.config, &mut rand_pcg::Pcg64::seed_from_u64(1)).unwrap();
        model.snapshot(9, 120).unwrap()
    }

    #[test]
    fn round_trip_is_bit_exact_and_every_damage_is_refused_by_name() {
        let (spec, snap) = (spec(), snapshot(&spec()));
        let bytes = encode(&spec, &snap, 700).unwrap();
        let back = decode(&bytes).unwrap();
        assert_eq!((back.spec, back.steps, back.snapshot.version, back.snapshot.updates), (spec.clone(), 700, 9, 120));
        let again = encode(&spec, &back.snapshot, 700).unwrap();
        let tensors = |b: &[u8]| {
            let mut v: Vec<(String, Vec<usize>, Vec<u8>)> =
                safetensors::SafeTensors::deserialize(b).unwrap().tensors().into_iter().map(|(n, t)| (n, t.shape().to_vec(), t.data().to_vec())).collect();
            v.sort();
            v
        };
        assert!(tensors(&again) == tensors(&bytes), "the networks did not come back bit for bit");
        // Truncated anywhere, or any byte flipped: refused, never a model.
        for cut in [0, 7, bytes.len() / 2, bytes.len() - 1] {
            assert!(matches!(decode(&bytes[..cut]), Err(ModelFileError::Invalid(_))), "cut at {cut}");
        }
        for i in (0..bytes.len()).step_by(97) {
            let mut bad = bytes.clone();
            bad[i] ^= 0x04;
            assert!(decode(&bad).is_err(), "byte {i} flipped and still read");
        }
    }

    #[test]
    fn other_formats_and_mismatched_shapes_are_refused() {
        let (spec, snap) = (spec(), snapshot(&spec()));
        let bytes = encode(&spec, &snap, 0).unwrap();
        // Re-sign the metadata with another format: refused as a format, not as corruption.
        let (meta0, tensors) = signed_file::decode(&bytes, META_KEY).unwrap();
        let resign = |meta: String| signed_file::encode(META_KEY, meta, &tensors).unwrap();
        let meta = meta0.replace("\"format\":1", "\"format\":2");
        assert!(matches!(decode(&resign(meta)), Err(ModelFileError::Format(2))));
        // A spec whose dimensions the networks do not have: inputs, or a narrower hidden layer
        // than the networks carry (which would plan at a cost the spec was not admitted for).
        for (spec_text, names) in
            [(meta0.replace("\"obs_dim\":3", "\"obs_dim\":4"), "dynamics.0"), (meta0.replace("\"hidden_dim\":16", "\"hidden_dim\":8"), "model.hidden_dim")]
        {
            match decode(&resign(spec_text)) {
                Err(ModelFileError::Invalid(m)) => assert!(m.contains(names) || m.contains("outputs"), "{m}"),
                other => panic!("{:?}", other.map(|_| ())),
            }
        }
    }
}
