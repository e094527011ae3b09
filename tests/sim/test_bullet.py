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
