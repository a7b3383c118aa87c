//! Tensor names of the files wrizz loads, mapped onto the model's (see `model`).
//!
//! Three layouts:
//! - wrizz: the model's own names (`conv1.*`, `layer1.0.*`, `bottleneck.N.*`,
//!   `decoder.<stage>.<0|1>.{conv,bn}.*`, `head.*`);
//! - torchvision ResNet-18: the same encoder names, plus `fc.*` (the classifier, never used);
//! - the authors' `TravNetUp3NNRGB` (architectures/travnet.py): `block1.0` = conv1, `block1.1` =
//!   bn1, `block2.1` = layer1 (`block2.0` is the max-pool), `block3..5` = layer2..4,
//!   `bottleneck.{0,2}` (the ReLUs sit at 1 and 3), `convUp{k}{A,B}.{0,1}` = decoder stage k-1,
//!   conv before (A) or after (B) the upsampling, `.0` the conv and `.1` its BatchNorm, and
//!   `final` = head.
//!
//! The prefixes of wrapped models, `module.` (nn.DataParallel) and `_orig_mod.` (torch.compile),
//! are dropped in every layout. `copy_by_name` loads a
//! file's tensors into a model and insists that every tensor the layout should provide is there.

use anyhow::{bail, Result};
use std::path::Path;
use tch::{nn, Tensor};

use super::model;

/// Where a file's names come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    Wrizz,
    Torchvision,
    Reference,
}

impl std::fmt::Display for Layout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Layout::Wrizz => "wrizz",
            Layout::Torchvision => "torchvision ResNet-18",
            Layout::Reference => "W-RIZZ reference (TravNetUp3NNRGB)",
        })
    }
}

/// Whether a model name belongs to the ResNet-18 encoder (what torchvision weights cover).
pub fn is_encoder(ours: &str) -> bool {
    ["conv1.", "bn1.", "layer1.", "layer2.", "layer3.", "layer4."]
        .iter()
        .any(|p| ours.starts_with(p))
}

/// A name without the prefixes that wrapping a model adds to its state_dict: `module.`
/// (nn.DataParallel, DistributedDataParallel) and `_orig_mod.` (torch.compile), in any order.
fn strip_wrappers(name: &str) -> &str {
    let mut name = name;
    while let Some(inner) = name
        .strip_prefix("module.")
        .or_else(|| name.strip_prefix("_orig_mod."))
    {
        name = inner;
    }
    name
}

/// The layout of a file with these tensor names.
pub fn detect<'a>(names: impl IntoIterator<Item = &'a str>) -> Layout {
    let mut layout = Layout::Torchvision;
    for n in names {
        let n = strip_wrappers(n);
        if n.starts_with("block1.") || n.starts_with("convUp") || n.starts_with("final.") {
            return Layout::Reference;
        }
        if n.starts_with("decoder.") || n.starts_with("head.") {
            layout = Layout::Wrizz;
        }
    }
    layout
}

/// The model's name for a file's tensor name, or None when the layout has no such tensor.
pub fn to_wrizz(layout: Layout, name: &str) -> Option<String> {
    let name = strip_wrappers(name);
    match layout {
        Layout::Wrizz => Some(name.to_owned()),
        Layout::Torchvision => is_encoder(name).then(|| name.to_owned()),
        Layout::Reference => reference_to_wrizz(name),
    }
}

fn reference_to_wrizz(name: &str) -> Option<String> {
    let (head, rest) = name.split_once('.')?;
    let mapped = match head {
        "block1" => {
            let (i, leaf) = rest.split_once('.')?;
            match i {
                "0" => format!("conv1.{leaf}"),
                "1" => format!("bn1.{leaf}"),
                _ => return None,
            }
        }
        "block2" => format!("layer1.{}", rest.strip_prefix("1.")?),
        "block3" => format!("layer2.{rest}"),
        "block4" => format!("layer3.{rest}"),
        "block5" => format!("layer4.{rest}"),
        "bottleneck" => {
            let (i, leaf) = rest.split_once('.')?;
            let ours = match i {
                "0" => 0,
                "2" => 1,
                _ => return None,
            };
            format!("bottleneck.{ours}.{leaf}")
        }
        "final" => format!("head.{rest}"),
        up => {
            let spec = up.strip_prefix("convUp")?;
            let side = spec.chars().last()?;
            let k = &spec[..spec.len() - side.len_utf8()];
            let stage: usize = k.parse().ok().filter(|k| (1..=5).contains(k))?;
            let half = match side {
                'A' => 0,
                'B' => 1,
                _ => return None,
            };
            let (i, leaf) = rest.split_once('.')?;
            let part = match i {
                "0" => "conv",
                "1" => "bn",
                _ => return None,
            };
            format!("decoder.{}.{half}.{part}.{leaf}", stage - 1)
        }
    };
    Some(mapped)
}

/// The reference's name for one of the model's (the inverse of `to_wrizz(Reference, _)`).
pub fn to_reference(ours: &str) -> Option<String> {
    let (head, rest) = ours.split_once('.')?;
    Some(match head {
        "conv1" => format!("block1.0.{rest}"),
        "bn1" => format!("block1.1.{rest}"),
        "layer1" => format!("block2.1.{rest}"),
        "layer2" => format!("block3.{rest}"),
        "layer3" => format!("block4.{rest}"),
        "layer4" => format!("block5.{rest}"),
        "bottleneck" => {
            let (i, leaf) = rest.split_once('.')?;
            let theirs = match i {
                "0" => 0,
                "1" => 2,
                _ => return None,
            };
            format!("bottleneck.{theirs}.{leaf}")
        }
        "head" => format!("final.{rest}"),
        "decoder" => {
            let mut parts = rest.splitn(4, '.');
            let stage: usize = parts.next()?.parse().ok()?;
            let side = match parts.next()? {
                "0" => "A",
                "1" => "B",
                _ => return None,
            };
            let i = match parts.next()? {
                "conv" => 0,
                "bn" => 1,
                _ => return None,
            };
            format!("convUp{}{side}.{i}.{}", stage + 1, parts.next()?)
        }
        _ => return None,
    })
}

/// What `init_encoder` took from a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InitReport {
    pub loaded: usize,
    /// File tensors left out: `fc.*` of torchvision, the final layer, names the model lacks.
    pub ignored: Vec<String>,
    pub layout: Layout,
}

#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    /// `--init`: the final layer is the new task's, never loaded.
    Init,
    /// `eval`/`predict`: every tensor.
    Model,
}

/// Copies `tensors` into `vs` under the model's names. Every tensor the file's layout should
/// provide must be there with the model's shape; else the error lists the model's tensors the
/// file lacks and the file's tensors that matched nothing.
pub fn copy_by_name(
    vs: &mut nn::VarStore,
    file: &Path,
    tensors: Vec<(String, Tensor)>,
    purpose: Purpose,
) -> Result<InitReport> {
    let layout = detect(tensors.iter().map(|(n, _)| n.as_str()));
    let mut vars = vs.variables();
    let expected = |ours: &str| match (layout, purpose) {
        (Layout::Torchvision, _) => is_encoder(ours),
        (_, Purpose::Init) => !ours.starts_with(model::HEAD_PREFIX),
        (_, Purpose::Model) => true,
    };
    let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
    if layout == Layout::Torchvision && !names.iter().any(|n| is_encoder(strip_wrappers(n))) {
        bail!("{}: {}", file.display(), describe_unknown(&names));
    }
    if layout == Layout::Torchvision && purpose == Purpose::Model {
        bail!(
            "{}: holds {layout} names only (an encoder, no decoder or head), so it cannot predict; use it as `wrizz train --init`",
            file.display()
        );
    }
    let mut loaded: Vec<String> = Vec::new();
    let mut ignored = Vec::new();
    let mut unmatched = Vec::new();
    for (name, src) in tensors {
        let ours = to_wrizz(layout, &name);
        let Some(ours) = ours.filter(|o| vars.contains_key(o) && expected(o)) else {
            let known_extra = match layout {
                Layout::Torchvision => strip_wrappers(&name).starts_with("fc."),
                _ => {
                    purpose == Purpose::Init
                        && to_wrizz(layout, &name)
                            .is_some_and(|o| o.starts_with(model::HEAD_PREFIX))
                }
            };
            if known_extra {
                ignored.push(name);
            } else {
                unmatched.push(name);
            }
            continue;
        };
        let dst = vars.get_mut(&ours).expect("checked above");
        if dst.size() != src.size() {
            let head_hint = if ours.starts_with(model::HEAD_PREFIX) {
                " (a final layer for another number of classes, like the authors' 25-class RUGD segmentation pretraining, can initialise training with `--init` but cannot predict traversability)"
            } else {
                ""
            };
            bail!(
                "{}: tensor {name} has shape {:?}, the model expects {:?}{head_hint}",
                file.display(),
                src.size(),
                dst.size()
            );
        }
        if loaded.contains(&ours) {
            bail!(
                "{}: two tensors map to {ours} (the second: {name})",
                file.display()
            );
        }
        tch::no_grad(|| dst.copy_(&src.to_kind(dst.kind()).to_device(dst.device())));
        loaded.push(ours);
    }
    let mut missing: Vec<String> = vars
        .keys()
        .filter(|n| expected(n) && !loaded.contains(n))
        .cloned()
        .collect();
    if !missing.is_empty() {
        missing.sort();
        unmatched.sort();
        let wanted = vars.keys().filter(|n| expected(n)).count();
        bail!(
            "{}: read as {layout} names, {} of the {wanted} tensors expected matched. The model's tensors not in the file ({}): {}. The file's tensors that match nothing ({}): {}",
            file.display(),
            loaded.len(),
            missing.len(),
            name_list(&missing),
            unmatched.len(),
            name_list(&unmatched)
        );
    }
    if purpose == Purpose::Model && !unmatched.is_empty() {
        unmatched.sort();
        bail!(
            "{}: read as {layout} names, it holds {} tensors the model does not have: {}. A model for eval or predict must match the model exactly (another architecture or a later wrizz?)",
            file.display(),
            unmatched.len(),
            name_list(&unmatched)
        );
    }
    ignored.extend(unmatched);
    ignored.sort();
    Ok(InitReport {
        loaded: loaded.len(),
        ignored,
        layout,
    })
}

/// What a file holds whose names fit no layout: a wrizz resume file, or names unknown here.
fn describe_unknown(names: &[&str]) -> String {
    let resume = names.contains(&"position") && names.iter().any(|n| n.starts_with("student/"));
    if resume {
        return "a wrizz resume file (student, teacher and Adam state for --resume), not a model: pass the run directory, or its best.safetensors or last.safetensors".into();
    }
    let mut sorted: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    sorted.sort();
    format!(
        "none of its {} tensors has a name of a model wrizz knows (torchvision ResNet-18, a wrizz checkpoint, the authors' TravNet): {}",
        sorted.len(),
        name_list(&sorted)
    )
}

/// Up to 12 names, then how many more.
fn name_list(names: &[String]) -> String {
    const SHOWN: usize = 12;
    if names.is_empty() {
        return "none".into();
    }
    let mut s = names[..names.len().min(SHOWN)].join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(" and {} more", names.len() - SHOWN));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::model::TravNet;
    use tch::{nn, Device};

    #[test]
    fn reference_names_map_as_travnet_py_lays_them_out() {
        // Written out from architectures/travnet.py's module tree, not derived from the code.
        let pairs = [
            ("conv1.weight", "block1.0.weight"),
            ("bn1.running_var", "block1.1.running_var"),
            ("bn1.num_batches_tracked", "block1.1.num_batches_tracked"),
            ("layer1.0.conv1.weight", "block2.1.0.conv1.weight"),
            ("layer1.1.bn2.bias", "block2.1.1.bn2.bias"),
            (
                "layer2.0.downsample.0.weight",
                "block3.0.downsample.0.weight",
            ),
            ("layer3.1.conv2.weight", "block4.1.conv2.weight"),
            (
                "layer4.0.downsample.1.running_mean",
                "block5.0.downsample.1.running_mean",
            ),
            ("bottleneck.0.weight", "bottleneck.0.weight"),
            ("bottleneck.1.weight", "bottleneck.2.weight"),
            ("decoder.0.0.conv.weight", "convUp1A.0.weight"),
            ("decoder.0.1.bn.weight", "convUp1B.1.weight"),
            ("decoder.2.0.bn.running_mean", "convUp3A.1.running_mean"),
            ("decoder.4.1.bn.bias", "convUp5B.1.bias"),
            ("head.weight", "final.weight"),
            ("head.bias", "final.bias"),
        ];
        for (ours, theirs) in pairs {
            assert_eq!(to_reference(ours).as_deref(), Some(theirs), "{ours}");
            assert_eq!(
                to_wrizz(Layout::Reference, theirs).as_deref(),
                Some(ours),
                "{theirs}"
            );
        }
        assert_eq!(
            to_wrizz(Layout::Reference, "module.convUp2A.0.weight").as_deref(),
            Some("decoder.1.0.conv.weight")
        );
        for unknown in [
            "block2.0.weight",
            "bottleneck.1.weight",
            "convUp6A.0.weight",
            "convUp1é.0.weight",
            "x.y",
        ] {
            assert_eq!(to_wrizz(Layout::Reference, unknown), None, "{unknown}");
        }
    }

    #[test]
    fn every_model_name_round_trips_through_the_reference_layout() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let names: Vec<String> = vs.variables().into_keys().collect();
        let theirs: Vec<String> = names.iter().map(|n| to_reference(n).unwrap()).collect();
        assert_eq!(detect(theirs.iter().map(String::as_str)), Layout::Reference);
        for (ours, t) in names.iter().zip(&theirs) {
            assert_eq!(to_wrizz(Layout::Reference, t).as_ref(), Some(ours));
        }
        let mut unique = theirs.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), names.len());
        assert_eq!(detect(names.iter().map(String::as_str)), Layout::Wrizz);
    }

    #[test]
    fn wrapped_models_names_lose_their_wrappers_prefixes() {
        // nn.DataParallel(torch.compile(net)) and torch.compile(nn.DataParallel(net)), as
        // torch 2.13 names their state_dicts.
        for theirs in [
            "module.convUp2A.0.weight",
            "_orig_mod.convUp2A.0.weight",
            "module._orig_mod.convUp2A.0.weight",
            "_orig_mod.module.convUp2A.0.weight",
        ] {
            assert_eq!(detect([theirs]), Layout::Reference, "{theirs}");
            assert_eq!(
                to_wrizz(Layout::Reference, theirs).as_deref(),
                Some("decoder.1.0.conv.weight"),
                "{theirs}"
            );
        }
        assert_eq!(detect(["_orig_mod.head.bias"]), Layout::Wrizz);
        assert_eq!(
            to_wrizz(Layout::Torchvision, "_orig_mod.layer1.0.conv1.weight").as_deref(),
            Some("layer1.0.conv1.weight")
        );
        // Only leading prefixes go.
        assert_eq!(
            to_wrizz(Layout::Wrizz, "head.module.x").as_deref(),
            Some("head.module.x")
        );
    }

    #[test]
    fn a_compiled_torchvision_resnet_initialises_the_encoder_and_ignores_fc() {
        use crate::train::checkpoint;
        use crate::train::pth::tests::write_torch_save;
        let dir = tempfile::tempdir().unwrap();
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let mut theirs: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(n, _)| is_encoder(n))
            .map(|(n, t)| {
                // Moved off the model's own values, so that a tensor left out shows.
                let t = match t.kind() {
                    tch::Kind::Float => t.detach() + 1.0,
                    _ => t.detach().copy(),
                };
                (format!("_orig_mod.{n}"), t)
            })
            .collect();
        theirs.sort_by(|a, b| a.0.cmp(&b.0));
        theirs.push((
            "_orig_mod.fc.weight".into(),
            Tensor::zeros([1000, 512], (tch::Kind::Float, Device::Cpu)),
        ));
        let pth = dir.path().join("resnet18-compiled.pth");
        write_torch_save(&pth, &theirs);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let report = checkpoint::init_encoder(&mut vs, &pth).unwrap();
        assert_eq!(report.layout, Layout::Torchvision);
        assert_eq!(report.loaded, 120);
        assert_eq!(report.ignored, vec!["_orig_mod.fc.weight"]);
        let v = vs.variables();
        let (_, conv1) = theirs
            .iter()
            .find(|(n, _)| n == "_orig_mod.conv1.weight")
            .unwrap();
        assert!(v["conv1.weight"].equal(conv1));
    }

    #[test]
    fn torchvision_files_give_the_encoder_only() {
        let names = ["conv1.weight", "layer4.1.bn2.bias", "fc.weight", "fc.bias"];
        assert_eq!(detect(names), Layout::Torchvision);
        assert_eq!(
            to_wrizz(Layout::Torchvision, "layer4.1.bn2.bias").as_deref(),
            Some("layer4.1.bn2.bias")
        );
        assert_eq!(to_wrizz(Layout::Torchvision, "fc.weight"), None);
    }

    /// A random model with moved BatchNorm statistics, and its tensors under the reference's
    /// names.
    fn model_in_reference_names() -> (nn::VarStore, TravNet, Vec<(String, Tensor)>) {
        let _rng = crate::train::torch_rng::seeded(5);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let x = Tensor::randn([2, 3, 32, 48], (tch::Kind::Float, Device::Cpu));
        let _ = net.forward_t(&x, true);
        let mut theirs: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(n, t)| (to_reference(&n).unwrap(), t.detach().copy()))
            .collect();
        theirs.sort_by(|a, b| a.0.cmp(&b.0));
        (vs, net, theirs)
    }

    #[test]
    fn a_reference_state_dict_gives_the_same_map_as_our_checkpoint() {
        use crate::train::checkpoint;
        use crate::train::pth::tests::write_torch_save;
        let dir = tempfile::tempdir().unwrap();
        let (vs, net, theirs) = model_in_reference_names();
        let pth = dir.path().join("TravNetUp3NN.pth");
        write_torch_save(&pth, &theirs);
        let ours = dir.path().join("m.safetensors");
        checkpoint::save_weights(&vs, &ours).unwrap();
        std::fs::write(
            checkpoint::sidecar_path(&ours),
            serde_json::to_vec(&checkpoint::tests::sidecar()).unwrap(),
        )
        .unwrap();
        let a = checkpoint::load(&pth, Device::Cpu).unwrap();
        let b = checkpoint::load(&ours, Device::Cpu).unwrap();
        assert_eq!(a.sidecar.size, checkpoint::REFERENCE_SIZE);
        let _rng = crate::train::torch_rng::exclusive();
        let x = Tensor::randn([1, 3, 64, 96], (tch::Kind::Float, Device::Cpu));
        let original = tch::no_grad(|| net.forward_t(&x, false));
        let from_pth = tch::no_grad(|| a.net.forward_t(&x, false));
        let from_ours = tch::no_grad(|| b.net.forward_t(&x, false));
        assert_eq!((&from_pth - &from_ours).abs().max().double_value(&[]), 0.0);
        assert_eq!((&from_pth - &original).abs().max().double_value(&[]), 0.0);
        // Every tensor arrived, counters included.
        let va = a.vs.variables();
        for (n, t) in vs.variables() {
            assert!(va[&n].equal(&t), "{n}");
        }
        assert_eq!(va["layer1.0.bn1.num_batches_tracked"].int64_value(&[]), 1);
    }

    #[test]
    fn a_25_class_head_initialises_all_but_final_and_cannot_predict() {
        use crate::train::checkpoint;
        use crate::train::pth::tests::write_torch_save;
        let dir = tempfile::tempdir().unwrap();
        let (_vs, _net, mut theirs) = model_in_reference_names();
        for (n, t) in theirs.iter_mut() {
            if n == "final.weight" {
                *t = Tensor::ones([25, 32, 1, 1], (tch::Kind::Float, Device::Cpu));
            } else if n == "final.bias" {
                *t = Tensor::ones([25], (tch::Kind::Float, Device::Cpu));
            }
        }
        let pth = dir.path().join("TravNetUp3NN_RUGD_Pretrain.pth");
        write_torch_save(&pth, &theirs);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let report = checkpoint::init_encoder(&mut vs, &pth).unwrap();
        assert_eq!(report.layout, Layout::Reference);
        assert_eq!(report.loaded, theirs.len() - 2);
        assert_eq!(report.ignored, vec!["final.bias", "final.weight"]);
        let v = vs.variables();
        let block = theirs
            .iter()
            .find(|(n, _)| n == "convUp2B.1.running_var")
            .unwrap();
        assert!(v["decoder.1.1.bn.running_var"].equal(&block.1));
        let err = format!("{:#}", checkpoint::load(&pth, Device::Cpu).err().unwrap());
        assert!(
            err.contains("tensor final.") && err.contains("25-class"),
            "{err}"
        );
    }

    #[test]
    fn a_file_in_another_layout_fails_listing_both_sides() {
        use crate::train::checkpoint;
        use crate::train::pth::tests::write_torch_save;
        let dir = tempfile::tempdir().unwrap();
        let (_vs, _net, theirs) = model_in_reference_names();
        // The decoder under other names: `up1a.conv.weight` for `convUp1A.0.weight`, ...
        let renamed: Vec<(String, Tensor)> = theirs
            .into_iter()
            .map(|(n, t)| (n.replace("convUp", "up").replace("A.0.", "a.conv."), t))
            .collect();
        let pth = dir.path().join("other.pth");
        write_torch_save(&pth, &renamed);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let err = format!("{:#}", checkpoint::init_encoder(&mut vs, &pth).unwrap_err());
        assert!(err.contains("other.pth"), "{err}");
        assert!(err.contains("decoder.0.0.conv.weight"), "model side: {err}");
        assert!(err.contains("up1a.conv.weight"), "file side: {err}");
        assert!(err.contains("tensors expected matched"), "{err}");

        // A file with one right tensor no longer "loads" with one match.
        let one = dir.path().join("converted.safetensors");
        let w = Tensor::zeros([64, 3, 7, 7], (tch::Kind::Float, Device::Cpu));
        Tensor::write_safetensors(&[("conv1.weight", &w)], &one).unwrap();
        let err = format!("{:#}", checkpoint::init_encoder(&mut vs, &one).unwrap_err());
        assert!(
            err.contains("1 of the 120 tensors expected matched"),
            "{err}"
        );
        assert!(err.contains("bn1.bias"), "{err}");
    }
}
