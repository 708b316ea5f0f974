# Under a minute (the tests' preset): one episode of each of two short scenarios, one recorded.
episodes_per_scenario: 1
scenarios: [merge, intersection]
videos_per_scenario: 1
