import pytest

from advrl.policy.config import ASSET_CHECKPOINT, PolicyConfig, PolicyTrainConfig


def test_defaults_are_valid():
    PolicyTrainConfig()
    cfg = PolicyConfig()
    assert cfg.checkpoint_path() == ASSET_CHECKPOINT
    assert PolicyConfig(name="paper_ppo", checkpoint="/x/y.pkl").checkpoint_path().name == "y.pkl"


@pytest.mark.parametrize(
    "kw, msg",
    [
        (
            {"a2c_gamma": 1.5},
            r"policy\.train\.a2c_gamma=1\.5 is out of range: allowed 0 <= a2c_gamma <= 1",
        ),
        ({"bc_batch_size": 0}, r"policy\.train\.bc_batch_size=0 .*allowed 1\.\.65536"),
        ({"renderer": "opengl"}, r"policy\.train\.renderer='opengl' is not allowed: choose one of fast, gymnasium"),
        ({"a2c_optimizer": "sgd"}, r"policy\.train\.a2c_optimizer='sgd' .*choose one of adam, rmsprop"),
        ({"bc": False, "a2c_init": "bc"}, r"policy\.train\.a2c_init='bc' .*scratch or a checkpoint path"),
        ({"workers": 2.5}, r"policy\.train\.workers=2\.5"),
        ({"a2c": "yes"}, r"policy\.train\.a2c='yes' is not allowed: choose one of True, False"),
    ],
)
def test_train_config_ranges(kw, msg):
    with pytest.raises(ValueError, match=msg):
        PolicyTrainConfig(**kw)


def test_policy_config_ranges():
    with pytest.raises(ValueError, match=r"policy\.name='ppo' is not allowed: choose one of a2c, paper_ppo, custom"):
        PolicyConfig(name="ppo")
    with pytest.raises(ValueError, match=r"policy\.eval_gray_dtype"):
        PolicyConfig(eval_gray_dtype="float16")


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown keys \\['lr'\\]"):
        PolicyTrainConfig.from_dict({"lr": 1.0})
    assert PolicyTrainConfig.from_dict({"a2c_lr": 1e-4}).a2c_lr == 1e-4
