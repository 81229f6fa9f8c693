"""``build_byte_tokenizer`` names the special tokens a processor reads by attribute."""

import pytest
from transformers import AutoTokenizer

from wamcore.backbone.tokenizer import build_byte_tokenizer

INTERNVL = {"context_image_token": "<IMG_CONTEXT>", "start_image_token": "<img>", "end_image_token": "</img>"}


def test_named_tokens_are_attributes_that_survive_save_and_load(tmp_path):
    tok = build_byte_tokenizer(["<|im_start|>", "<|im_end|>"], named_tokens=INTERNVL)
    for attr, text in INTERNVL.items():
        assert getattr(tok, attr) == text
        assert getattr(tok, f"{attr}_id") == tok.convert_tokens_to_ids(text)
    # named tokens not listed are added after the listed ones, before the pad token and bytes
    assert [tok.convert_tokens_to_ids(t) for t in ("<|im_start|>", "<|im_end|>", *INTERNVL.values())] == [0, 1, 2, 3, 4]
    tok.save_pretrained(tmp_path)
    again = AutoTokenizer.from_pretrained(tmp_path)
    for attr, text in INTERNVL.items():
        assert getattr(again, attr) == text
    assert again("a<img>b")["input_ids"][1] == tok.start_image_token_id


def test_a_named_token_already_listed_keeps_its_id():
    tok = build_byte_tokenizer(["<image>", "<|pad|>"], named_tokens={"image_token": "<image>"})
    assert tok.image_token == "<image>" and tok.image_token_id == 0


@pytest.mark.parametrize("named, field", [({"ctx": "<x>"}, "'ctx'"), ({"image_token": ""}, "named_tokens['image_token']")])
def test_bad_named_tokens_name_the_field(named, field):
    with pytest.raises(ValueError, match="named_tokens") as info:
        build_byte_tokenizer([], named_tokens=named)
    assert field in str(info.value)
