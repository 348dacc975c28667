name: single_flexible
