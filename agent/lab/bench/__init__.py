"""`parkagent bench`: the agent's speed, memory and latency against a straightforward
baseline, measured side by side in one run (issue 4).

Every measurement that is timed or whose memory is read runs in a child process of its own
(agent.lab.bench.proc), pinned to one CPU with every thread pool at one thread, so that the
ratios compare like with like on a machine that other work shares: absolute times on such
a machine mean little, ratios taken in the same run mean more.
"""
