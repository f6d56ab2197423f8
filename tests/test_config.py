"""Configuration: resolved defaults."""

from ppl_rl.config import load_config

def test_lifelong_learning_rate_resolves_to_the_method_default():
    from ppl_rl.config import LIFELONG_LR

    assert load_config(["method=ppl"]).train.lr_lifelong == LIFELONG_LR["ppl"]
    assert load_config(["method=sequential"]).train.lr_lifelong == load_config([]).train.lr_backbone
    assert load_config(["method=lora", "train.lr_lifelong=0.005"]).train.lr_lifelong == 0.005
