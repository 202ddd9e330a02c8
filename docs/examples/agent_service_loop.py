"""Finetune a pretrained agent from a loop your program owns: it asks `fowm-agent serve --learn`
for actions, steps the env itself, and tells the agent what happened (docs/agent-service.md).

    fowm-agent collect --task xarm/reach --policy scripted:noise=mixed --episodes 100 --out runs/data
    fowm-agent train --task xarm/reach --dataset runs/data --out runs/reach --set train_steps=0
    fowm-server keygen --out learner.key
    fowm-agent serve --task xarm/reach --checkpoint runs/reach --learn --name lab-agent \\
        --listen tcp/127.0.0.1:7448 --learner-key-file learner.key.pub &
    python agent_service_loop.py --agent tcp/127.0.0.1:7448 --name lab-agent --key learner.key --episodes 20
"""

from __future__ import annotations

import argparse
import time

import fowm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agent", default="tcp/127.0.0.1:7448", help="the agent service's endpoint")
    parser.add_argument("--name", default="lab-agent", help="the agent's --name")
    parser.add_argument("--namespace", default="fowm", help="the agent's --namespace")
    parser.add_argument("--key", required=True, help="the learner's secret key file (its .pub is the agent's)")
    parser.add_argument("--episodes", type=int, default=20, help="online episodes to run")
    parser.add_argument("--connect", default=None,
                        help="a fowm-server for the env (default: one started for this script)")
    args = parser.parse_args()

    agent = fowm.AgentClient(args.agent, name=args.name, namespace=args.namespace,
                             signing_key=fowm.client.read_signing_key(args.key))
    env = agent.make_env(connect=args.connect)  # the agent's task, stepped as it was trained
    try:
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=episode)
            t0, success = True, False
            while True:
                action = agent.act(obs, t0=t0)
                t0 = False
                next_obs, reward, terminated, truncated, info = env.step(action)
                success |= bool(info["is_success"])
                agent.observe(obs=obs, action=action, reward=reward, next_obs=next_obs, terminated=terminated,
                              truncated=truncated, success=info["is_success"])
                obs = next_obs
                if terminated or truncated:
                    break
            status = agent.status()
            print(f"episode {episode}: success {success}, updates {status['updates']}, "
                  f"{status['pending_updates']} pending")
        while agent.status()["pending_updates"] > 0:  # let learning catch up with the data
            time.sleep(0.2)
        print(f"saved {agent.save()}")
    finally:
        env.close()
        agent.close()


if __name__ == "__main__":
    main()
