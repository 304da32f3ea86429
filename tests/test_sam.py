"""The SAM code path on randomly initialised SAMs built from segment-anything's own classes.

No SAM checkpoint can be had here: these tests check the plumbing (automatic masks on the first
frame, prompted tracking on the next ones, labels, checkpoint loading by path), not SAM's
segmentation quality.
"""

from functools import partial

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("segment_anything")

from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer  # noqa: E402

from fwm_gym.pipeline.segment import make_segmenter  # noqa: E402
from fwm_gym.pipeline.segment.sam import SamSegmenter  # noqa: E402
from fwm_gym.world.spec import load_spec  # noqa: E402


def tiny_sam(img_size=64, dim=32):
    torch.manual_seed(0)
    grid = img_size // 16
    return Sam(
        image_encoder=ImageEncoderViT(
            img_size=img_size,
            patch_size=16,
            embed_dim=dim,
            depth=1,
            num_heads=2,
            out_chans=dim,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            window_size=0,
            global_attn_indexes=(),
        ),
        prompt_encoder=PromptEncoder(embed_dim=dim, image_embedding_size=(grid, grid), input_image_size=(img_size, img_size), mask_in_chans=8),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(depth=1, embedding_dim=dim, mlp_dim=64, num_heads=2),
            transformer_dim=dim,
            iou_head_depth=1,
            iou_head_hidden_dim=16,
        ),
    ).eval()


PERMISSIVE = {"points_per_side": 4, "pred_iou_thresh": -10.0, "stability_score_thresh": -10.0, "box_nms_thresh": 1.0}


def test_sam_segments_a_sequence_with_stable_labels(scene):
    seg = SamSegmenter(model=tiny_sam(), max_area_fraction=1.0, generator_kwargs=PERMISSIVE)
    frames = [scene(cart_x=x) for x in (60.0, 62.0, 64.0)]
    out = seg.segment_sequence(frames)
    assert len(out) == 3
    labels = out[0].labels
    assert labels and all(lab.startswith("sam_") for lab in labels)
    assert all(s.labels == labels for s in out)
    for s in out:
        assert s.masks.shape == (len(labels), 100, 150) and s.masks.dtype == bool
        assert (s.extents >= s.masks).all()


def test_sam_without_checkpoint_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("FWM_SAM_CHECKPOINT", raising=False)
    with pytest.raises(ValueError, match="needs a checkpoint"):
        SamSegmenter()
    with pytest.raises(FileNotFoundError, match="not found"):
        make_segmenter("sam", load_spec("cartpole"), checkpoint="/no/such/sam.pth")
    monkeypatch.setenv("FWM_SAM_CHECKPOINT", "/no/such/sam.pth")
    with pytest.raises(FileNotFoundError):
        SamSegmenter()


@pytest.mark.slow
def test_sam_loads_a_vit_b_checkpoint_by_path(tmp_path, scene):
    from segment_anything import sam_model_registry

    torch.manual_seed(0)
    path = tmp_path / "sam_vit_b_random.pth"
    torch.save(sam_model_registry["vit_b"]().state_dict(), path)
    seg = SamSegmenter(checkpoint=path, model_type="vit_b", max_area_fraction=1.0, generator_kwargs={**PERMISSIVE, "points_per_side": 2})
    out = seg.segment_sequence([scene(), scene(cart_x=62.0)])
    assert out[0].labels == out[1].labels
