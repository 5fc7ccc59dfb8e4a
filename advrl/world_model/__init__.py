"""advrl.world_model: the attacker's learned world model (the paper's f-hat) and car dynamics g.

    config      WorldModelConfig (world_model.*), validated ranges; conf/world_model/default.yaml
    data        collect(): noisy-policy rollouts -> .npz shards + manifest.json;
                open_dataset() (verified), WorldModelDataModule / ShardStream (streamed, split by seed)
    vae         VAE on one gray frame at `resolution` (64) + VAEModule (MSE + free-bits KL)
    mdrnn       MDRNN: LSTM(latent + 3 -> 256), 5-Gaussian mixture over the next latent; gmm_nll
    dynamics    CarDynamics (g): car-frame MLP deltas + the physics' Euler integration
    predictor   WorldModel(vae, mdrnn, dynamics): initial_state / encode / step / imagine
    checkpoint  save_world_model / load_world_model (weights only, manifest, refusals)
    train       train_world_model(cfg, data_dir, out_dir), evaluate_world_model(models, data, seeds)

The attack needs only `checkpoint.load_world_model` and the `WorldModel` it returns.
"""
