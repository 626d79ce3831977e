"""``python -m ibev_energy.monitor.driver_wait``: the wait for a driver's publishers, on a fake
graph (no ROS)."""

from ibev_energy.monitor import driver_wait as dw


def test_the_driver_topics_are_the_contract_rows_of_the_driver():
    assert dw.DRIVER_TOPICS == ("plant/start", "plant/joint_states", "plant/battery",
                                "plant/motor", "plant/vehicle_speed")


def test_waits_until_every_driver_topic_has_a_publisher():
    now = [0.0]
    graph = {}

    def sleep(s):  # the driver's publishers appear one per poll
        now[0] += s
        for t in dw.DRIVER_TOPICS:
            if t not in graph:
                graph[t] = 1
                break

    lacking = dw.wait_for(lambda t: graph.get(t, 0), timeout_s=10.0, now_s=lambda: now[0],
                          sleep=sleep)
    assert lacking == [] and now[0] < 1.0


def test_times_out_naming_what_still_lacks_a_publisher():
    now = [0.0]
    graph = {"plant/joint_states": 1}  # counter-example: a driver without plant/start ...

    def sleep(s):
        now[0] += s

    lacking = dw.wait_for(lambda t: graph.get(t, 0), timeout_s=2.0, now_s=lambda: now[0],
                          sleep=sleep)
    assert "plant/start" in lacking and "plant/joint_states" not in lacking
    assert 2.0 <= now[0] < 2.2
