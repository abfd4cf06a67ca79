//! How a weights file's tensor names map onto the model's (MODEL.md §6): DA2's encoder
//! prefix and the tensors a file may carry that the network does not use. The names
//! themselves are the model's constructors' (`crate::expected_tensors`).

/// A DA2 checkpoint names the encoder `pretrained.`; the file format names it `encoder.`.
pub const DA2_ENCODER_PREFIX: &str = "pretrained.";
pub const ENCODER_PREFIX: &str = "encoder.";

/// The name a file tensor is validated under: `pretrained.X` becomes `encoder.X`.
pub fn canonical_name(name: &str) -> String {
    match name.strip_prefix(DA2_ENCODER_PREFIX) {
        Some(rest) => format!("{ENCODER_PREFIX}{rest}"),
        None => name.to_string(),
    }
}

// MODEL.md ambiguity: §6 lists `mask_token`, the `num_batches_tracked` counters and
// refinenet4's `resConfUnit1` among the names, but the network never reads them. They
// are optional here: accepted (without any shape or dtype check) when present, never
// required, and not written by `init_weights`.
/// Tensors a file may carry that the network does not use (checked after
/// [`canonical_name`]): the DINOv2 mask token, torchvision's BatchNorm counters and the
/// `resConfUnit1` of `refinenet4`, which has no skip input (MODEL.md §5.5).
pub fn is_ignored(canonical: &str) -> bool {
    canonical == "encoder.mask_token"
        || (canonical.starts_with("matcher.") && canonical.ends_with(".num_batches_tracked"))
        || canonical.starts_with("head.scratch.refinenet4.resConfUnit1.")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{expected_tensors, Config};
    use std::collections::HashSet;

    #[test]
    fn the_list_has_no_duplicates_and_the_base_model_has_the_expected_size() {
        let list = expected_tensors(&Config::base());
        let names: HashSet<_> = list.iter().map(|(n, _)| n.clone()).collect();
        assert_eq!(names.len(), list.len());
        let params: usize = list.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
        // ViT-B/14 (~86.6M) + ResNet18 stem/layer1 (~0.16M) + trunk (2 blocks, ~14.2M)
        // + embeddings/merges + DPT head: well over 100M, well under 130M.
        assert!((100_000_000..130_000_000).contains(&params), "{params}");
        assert!(names.contains("encoder.blocks.11.mlp.fc2.weight"));
        assert!(names.contains("head.scratch.refinenet4.resConfUnit2.conv1.weight"));
        assert!(!names.contains("head.scratch.refinenet4.resConfUnit1.conv1.weight"));
        assert!(!names.contains("head.resize_layers.2.weight"));
    }

    #[test]
    fn prefixes_and_ignored_names() {
        assert_eq!(canonical_name("pretrained.blocks.0.ls1.gamma"), "encoder.blocks.0.ls1.gamma");
        assert_eq!(canonical_name("head.norm.weight"), "head.norm.weight");
        assert!(is_ignored(&canonical_name("pretrained.mask_token")));
        assert!(is_ignored("matcher.layer1.0.bn2.num_batches_tracked"));
        assert!(is_ignored("head.scratch.refinenet4.resConfUnit1.conv2.bias"));
        assert!(!is_ignored("head.scratch.refinenet3.resConfUnit1.conv2.bias"));
    }
}
