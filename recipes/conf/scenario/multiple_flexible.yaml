name: multiple_flexible
