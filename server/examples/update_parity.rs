//! Runs gpmpc's world-model update on the weights and batches of a start file written by
//! `scripts/reference/update_parity.py`, and writes the trained state (weights, Adam moments,
//! target Qs) and each update's priorities for that script to compare with the reference's.
//! `cargo run --release -p gpmpc-server --example update_parity -- START OUT` (OUT is a
//! checkpoint, `store::checkpoint`'s format).
//!
//! The start file is safetensors: the networks in [`WorldModel::export_state`]'s names,
//! `batch<k>.obs` `[H+1, B, obs]`, `.actions` `[H, B, act]`, `.rewards` `[H, B]`, `.weights`
//! `[B]` for k = 0, 1, ..., and in its metadata the training settings as JSON.
use gpmpc_server::config::AgentConfig;
use gpmpc_server::store::checkpoint::{self, Checkpoint, CheckpointMeta};
use gpmpc_server::world::{Batch, Losses, NamedTensor, WorldModel};
use rand::SeedableRng;
use safetensors::tensor::{Dtype, SafeTensors};

#[derive(serde::Deserialize)]
struct Settings {
    discount: f32,
    min_std: f32,
    learning_rate: f32,
    grad_clip_norm: f32,
    tau: f32,
    rho: f32,
    reward_coef: f32,
    value_coef: f32,
    consistency_coef: f32,
    summed_losses: bool,
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() == 3, "usage: update_parity START OUT");
    let bytes = std::fs::read(&args[1])?;
    let (_, header) = SafeTensors::read_metadata(&bytes)?;
    let settings: Settings =
        serde_json::from_str(header.metadata().as_ref().and_then(|m| m.get("settings")).ok_or_else(|| anyhow::anyhow!("no settings metadata"))?)?;
    let file = SafeTensors::deserialize(&bytes)?;
    let tensor = |name: &str| -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
        let v = file.tensor(name)?;
        anyhow::ensure!(v.dtype() == Dtype::F32, "{name}: not f32");
        Ok((v.shape().to_vec(), v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()))
    };
    let (obs_shape, _) = tensor("batch0.obs")?;
    let (act_shape, _) = tensor("batch0.actions")?;
    let (hidden, _) = tensor("dynamics.0.weight")?;
    let (ds, da) = (obs_shape[2], act_shape[2]);

    let mut cfg = AgentConfig::default();
    cfg.model.hidden_dim = hidden[0] as u32;
    cfg.planner.discount = settings.discount;
    cfg.planner.min_std = settings.min_std;
    let t = &mut cfg.training;
    (t.learning_rate, t.grad_clip_norm, t.tau, t.rho) = (settings.learning_rate, settings.grad_clip_norm, settings.tau, settings.rho);
    (t.reward_coef, t.value_coef, t.consistency_coef) = (settings.reward_coef, settings.value_coef, settings.consistency_coef);
    t.summed_losses = settings.summed_losses;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let mut model = WorldModel::new(ds, da, &cfg, &mut rng)?;
    // The file's weights over a fresh model's state: Adam's moments start at zero.
    let mut state = model.export_state();
    for t in state.tensors.iter_mut().filter(|t| !t.name.starts_with("optim.")) {
        let (shape, data) = tensor(&t.name)?;
        anyhow::ensure!(shape == t.shape, "{}: shape {shape:?}, the model's {:?}", t.name, t.shape);
        t.data = data;
    }
    model.import_state(&state).map_err(anyhow::Error::msg)?;

    let (mut priorities, mut updates, mut last) = (Vec::new(), 0, Losses::default());
    for k in 0.. {
        let Ok((shape, obs)) = tensor(&format!("batch{k}.obs")) else { break };
        let (h, n) = (shape[0] - 1, shape[1]);
        let batch = Batch {
            horizon: h,
            batch: n,
            obs,
            actions: tensor(&format!("batch{k}.actions"))?.1,
            rewards: tensor(&format!("batch{k}.rewards"))?.1,
            continues: vec![1.0; h * n],
            weights: tensor(&format!("batch{k}.weights"))?.1,
        };
        let out = model.update(&batch, &mut rng)?;
        println!("update {k}: {:?}", out.losses);
        (updates, last) = (k + 1, out.losses);
        priorities.push(NamedTensor { name: format!("priorities{k}"), shape: vec![n], data: out.priorities });
    }
    // The trained state is what a checkpoint holds; the priorities ride along as tensors.
    let state = model.export_state();
    let mut tensors = state.tensors;
    tensors.extend(priorities);
    let meta = CheckpointMeta {
        format: checkpoint::FORMAT,
        model_version: 0,
        updates_done: updates,
        transitions_stored: 0,
        losses: [last.reward, last.value, last.dynamics, last.policy],
        adam_steps: state.adam_steps.into_iter().collect(),
        trainer_rng: None,
        extra: Default::default(),
    };
    std::fs::write(&args[2], checkpoint::encode(&Checkpoint { meta, tensors })?)?;
    Ok(())
}
