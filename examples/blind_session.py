"""Run a blinded session over the REST API and print its results (the paper's Table III).

    python examples/blind_session.py --url http://127.0.0.1:8000 --token TOKEN
    python examples/blind_session.py --token TOKEN --auto-guess 1 --duration 2
    python examples/blind_session.py --token TOKEN --virtual --duration 5

The subject walks; each trial blends a world in, hidden, for ``--duration`` seconds;
then the subject names the world: typed here, drawn at random with ``--auto-guess`` (a
stand-in that shows the protocol and should score near chance), or, with
``--virtual``, named by the server's virtual subject from what it felt (its
familiarization walk makes the first trial take a little longer). Needs only httpx.
"""

import argparse
import random
import sys
import time

import httpx

WORLDS = "water,olive_oil,honey,peanut_butter,earth,moon,mars,jupiter"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--token", required=True, help="printed by 'exoworlds serve'")
    parser.add_argument("--subject", default="S01", help="pseudonymous subject code")
    parser.add_argument("--worlds", default=WORLDS, help="comma-separated world slugs")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per trial")
    parser.add_argument(
        "--seed", type=int, help="schedule seed: a reproducible session, not blind (default: drawn)"
    )
    parser.add_argument(
        "--auto-guess", type=int, metavar="SEED", help="guess at random instead of asking"
    )
    parser.add_argument(
        "--virtual", action="store_true", help="the server's virtual subject guesses"
    )
    return parser


def _check(response: httpx.Response) -> dict:
    if response.is_error:
        sys.exit(
            f"{response.request.method} {response.request.url.path}: "
            f"{response.status_code} {response.json().get('detail')}"
        )
    return response.json()


def _subject(api: httpx.Client, code: str) -> int:
    for subject in _check(api.get("/api/subjects")):
        if subject["code"] == code:
            return subject["id"]
    created = api.post("/api/subjects", json={"code": code, "body_mass_kg": 70, "height_m": 1.75})
    return _check(created)["id"]


def _await_guess(api: httpx.Client, session_id: int, n: int) -> None:
    while True:
        trial = _check(api.get(f"/api/blind-sessions/{session_id}"))["trials"][n]
        if trial["status"] != "running":
            return
        time.sleep(0.2)


def _await_virtual_guess(api: httpx.Client, session_id: int, n: int) -> str:
    while True:
        trial = _check(api.get(f"/api/blind-sessions/{session_id}"))["trials"][n]
        if trial["guess"] is not None:
            return trial["guess"]
        time.sleep(0.2)


def _ask(choices: list[str], rng: random.Random | None) -> str:
    if rng is not None:
        return rng.choice(choices)
    while True:
        answer = input(f"  which world? {', '.join(choices)}: ").strip()
        if answer in choices:
            return answer


def _print_results(results: dict) -> None:
    labels = results["labels"]
    print(f"\n{'world':<15}{'success':>8}")
    for label in labels:
        rate = results["success_rate"][label]
        print(f"{label:<15}{'-' if rate is None else f'{rate:.0%}':>8}")
    print("\nconfusion (rows: true world, columns: guess)")
    print(" " * 15 + "".join(f"{label[:6]:>7}" for label in labels))
    for label, row in zip(labels, results["confusion"]["matrix"], strict=True):
        print(f"{label:<15}" + "".join(f"{count:>7}" for count in row))
    accuracy = results["accuracy"]
    kappa = results["kappa"]
    print(
        f"\naccuracy {'-' if accuracy is None else f'{accuracy:.0%}'} (chance "
        f"{results['chance']:.0%}), p = {results['p_value']:.3g}, "
        f"kappa = {'-' if kappa is None else f'{kappa:.2f}'}, "
        f"{results['n_trials']} answered, {results['n_unanswered']} unanswered"
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    rng = None if args.auto_guess is None else random.Random(args.auto_guess)
    headers = {"Authorization": f"Bearer {args.token}"}
    # Generous: with --virtual the first `next` waits for the familiarization walk.
    with httpx.Client(base_url=args.url, headers=headers, timeout=120.0) as api:
        body = {
            "subject_id": _subject(api, args.subject),
            "environments": args.worlds.split(","),
            "repeats": args.repeats,
            "trial_duration_s": args.duration,
            "guesser": "virtual" if args.virtual else "human",
        }
        if args.seed is not None:  # a chosen seed: reproducible, so not blind
            body.update(seed=args.seed, reproducible=True)
        session = _check(api.post("/api/blind-sessions", json=body))
        _check(api.post("/api/session/start"))
        print(f"blind session {session['id']}: {len(session['trials'])} trials")
        try:
            for _ in session["trials"]:
                started = _check(api.post(f"/api/blind-sessions/{session['id']}/next"))
                n = started["n"]
                print(f"trial {n}: walking in a hidden world for {args.duration:g} s")
                _await_guess(api, session["id"], n)
                if args.virtual:
                    guess = _await_virtual_guess(api, session["id"], n)
                else:
                    guess = _ask(session["worlds"], rng)
                    url = f"/api/blind-sessions/{session['id']}/trials/{n}/guess"
                    _check(api.post(url, json={"environment": guess}))
                print(f"  guessed {guess}")
        except KeyboardInterrupt:
            _check(api.post(f"/api/blind-sessions/{session['id']}/abort"))
            print("\naborted")
        finally:
            api.post("/api/session/stop")
        done = _check(api.get(f"/api/blind-sessions/{session['id']}"))
        print("\ntrue worlds:", ", ".join(t["world"] or "?" for t in done["trials"]))
        _print_results(_check(api.get(f"/api/blind-sessions/{session['id']}/results")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
