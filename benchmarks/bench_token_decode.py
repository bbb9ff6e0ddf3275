"""The token VLA's acting call: the lean decode path against the Hugging Face forward, side by side.

Baseline: the greedy decode through ``LlamaForCausalLM.forward`` with its own KV cache (what
``TokenVLA.act`` ran before :mod:`eventsae.policies.builtin.token_vla.decoding`). Both run on the same
observations of a Meta-World batch; the actions must agree on every step.

    MUJOCO_GL=egl python benchmarks/bench_token_decode.py [--batch 5] [--threads 1] [--repeat 8]

Prints CPU milliseconds per call (best of ``--repeat`` rounds of 20 calls; CPU time, so other jobs on
the machine count less than in wall time) and the ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


@torch.inference_mode()
def hf_act(policy, obs) -> np.ndarray:
    """The greedy decode through the Hugging Face forward (the baseline)."""
    from eventsae.policies.builtin.common import encode_instructions

    images = torch.from_numpy(np.ascontiguousarray(obs.image))
    text = encode_instructions(policy.tokenizer, list(obs.instruction), policy.config.text_len)
    prefix = policy.embed_prefix(images, text, policy.state_tensor(obs))
    lm = policy.language_model
    out = lm(inputs_embeds=prefix, use_cache=True)
    cache = out.past_key_values
    bins = []
    for j in range(policy.config.action_dim):
        b = policy.action_logits(out.logits[:, -1]).argmax(-1)
        bins.append(b)
        if j + 1 < policy.config.action_dim:
            out = lm(inputs_embeds=lm.model.embed_tokens(policy.action_token_ids(b))[:, None], cache=cache, use_cache=True)
    return policy.centres[torch.stack(bins, 1)].numpy()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="token-vla")
    ap.add_argument("--batch", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from eventsae.envs import make_env
    from eventsae.policies.base import load_policy

    policy = load_policy(args.policy)
    env = make_env("reach-v3", args.batch, image_size=64)
    obs = env.reset(list(range(args.batch)), list(range(args.batch)))
    rng = np.random.default_rng(0)
    same = 0
    for _ in range(40):
        same += int(np.array_equal(policy.act(obs), hf_act(policy, obs)))
        obs = env.step(rng.uniform(-1, 1, (args.batch, env.action_dim)).astype(np.float32))
    env.close()
    best = {"Hugging Face forward": np.inf, "lean decode": np.inf}
    for _ in range(args.repeat):
        for name, fn in (("Hugging Face forward", lambda: hf_act(policy, obs)), ("lean decode", lambda: policy.act(obs))):
            t = time.process_time()
            for _ in range(20):
                fn()
            best[name] = min(best[name], (time.process_time() - t) / 20 * 1e3)
    print(f"{args.policy}, batch {args.batch}, {args.threads} thread(s); actions identical on {same}/40 steps")
    for name, ms in best.items():
        print(f"  {name:>22}: {ms:6.2f} CPU ms per act")
    print(f"  lean / Hugging Face: {best['Hugging Face forward'] / best['lean decode']:.2f}x faster")


if __name__ == "__main__":
    main()
