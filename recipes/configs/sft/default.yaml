# recipes/sft.py defaults (DIAL §3.1, §4.1; sized for 2 CPU cores): every value is the dataclass default.
{}
