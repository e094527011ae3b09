"""jpg.sim.bullet: PyBullet imported and connected without a word."""


def test_pybullet_says_nothing_and_an_unclosed_env_exits_silently(tmp_path):
    """PyBullet's C code prints its build time on import and "argv[0]=" on connecting, once
    per process (once per worker, into a run's log); and a script that never calls
    env.close() used to end with "Exception ignored in: BulletClient.__del__". Neither now."""
    import subprocess
    import sys

    script = "import gymnasium as gym\nimport jpg\nenv = gym.make('jpg/PushGrasp-v0')\nenv.reset(seed=0)\nprint('ok')\n"
    r = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout == "ok\n" and r.stderr == "", (r.stdout, r.stderr)


def test_the_client_looks_each_function_up_once_and_still_disconnects():
    """``Client`` keeps a function bound to its client id after the first lookup (a plain
    ``BulletClient`` makes a new one per access, a cost paid every simulation step); the
    kept function talks to its own client, and ``disconnect`` still marks the client gone."""
    from jpg.sim.bullet import Client, bullet_client, pybullet

    plain = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
    a, b = Client(connection_mode=pybullet.DIRECT), Client(connection_mode=pybullet.DIRECT)
    try:
        assert plain.getNumBodies is not plain.getNumBodies  # what Client saves
        assert a.getNumBodies is a.getNumBodies
        a.createMultiBody(baseMass=1.0)
        assert (a.getNumBodies(), b.getNumBodies()) == (1, 0)  # each bound to its own client
        assert a.POSITION_CONTROL == pybullet.POSITION_CONTROL
    finally:
        for c in (plain, a, b):
            c.disconnect()
    assert a._client == -1 and b._client == -1
